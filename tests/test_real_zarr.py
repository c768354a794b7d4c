"""A synchronised real-track recording written to the demonstration store (the simulator's layout)."""

import numpy as np
import pytest

from dsafe_agents.data.real import REAL_ENV_ID, write_real_episode
from dsafe_agents.data.store import DATA_ARRAYS, StoreError, open_store
from dsafe_env.real.patch_cropper import PatchCropper
from dsafe_env.real.sync import SyncConfig, synchronize
from dsafe_env.real.synthetic import SyntheticTrackConfig, synthetic_track_photo
from dsafe_env.real.track_map import TrackMap


@pytest.fixture(scope="module")
def recording():
    photo = synthetic_track_photo(SyntheticTrackConfig(num_obstacles=2), seed=7)
    track = TrackMap.from_image(photo.image, photo.homography, resolution=1.0)
    # a drive along the bottom straight at 10 units/s, mocap at 100 Hz with jitter and drops
    rng = np.random.default_rng(0)
    t = np.arange(0.0, 4.0, 0.01)
    keep = rng.random(len(t)) > 0.05
    t = t[keep] + rng.uniform(-0.001, 0.001, keep.sum())
    x0, y0 = track.centerline[0]
    poses = np.stack([x0 - 20 + 10 * t, np.full_like(t, y0), np.zeros_like(t)], -1)
    at = np.arange(0.1, 3.9, 0.1)
    actions = np.stack([np.zeros_like(at), np.full_like(at, 0.4)], -1)
    cropper = PatchCropper(photo.image, photo.homography, anchor_row=76)
    samples, stats = synchronize(t, poses, at, actions, SyncConfig(), image_fn=cropper)
    return photo, track, samples, stats, cropper


def test_store_has_the_simulator_layout(recording, tmp_path):
    photo, track, samples, stats, cropper = recording
    path = tmp_path / "real.zarr"
    assert write_real_episode(path, samples, track, "synthetic-7", collision_margin=1.2, stats=stats) == 0
    assert write_real_episode(path, samples[:10], track, "synthetic-7", collision_margin=1.2, stats=stats) == 1
    root = open_store(path)
    n = len(samples)
    np.testing.assert_array_equal(root["meta/episode_ends"][:], [n, n + 10])
    for name, (dtype, shape, _) in DATA_ARRAYS.items():
        assert root[f"data/{name}"].shape == (n + 10, *shape) and root[f"data/{name}"].dtype == np.dtype(dtype)
    assert root.attrs["env_id"] == REAL_ENV_ID and root.attrs["env_kwargs"]["map"] == "synthetic-7"
    assert root.attrs["real_sync_stats"][0]["tuples_emitted"] == stats.tuples_emitted
    np.testing.assert_array_equal(root["meta/episode_segment"][:], [0, 0])
    assert root.attrs["collections"][0]["spec"]["map"] == "synthetic-7"
    assert root.attrs["collections"][0]["attempts"] == 2
    state = root["data/state"][:n]
    np.testing.assert_allclose(state[:, 3], 10.0, atol=0.5)  # finite-difference speed along x
    np.testing.assert_array_equal(root["data/image"][5], cropper.crop(samples[5].pose))
    assert np.all(root["data/on_road"][:n]) and np.all(root["data/sdf"][:n] > 0)
    np.testing.assert_array_equal(root["data/action"][:n], np.stack([s.action for s in samples]).astype(np.float32))


def test_other_map_is_refused_and_nothing_changes(recording, tmp_path):
    photo, track, samples, stats, _ = recording
    path = tmp_path / "real.zarr"
    write_real_episode(path, samples, track, "synthetic-7")
    with pytest.raises(StoreError, match="refusing"):
        write_real_episode(path, samples, track, "another-track")
    assert open_store(path)["meta/episode_ends"].shape == (1,)
    with pytest.raises(ValueError, match="image_fn"):
        write_real_episode(path, [type(samples[0])(0.0, samples[0].pose, samples[0].velocity, samples[0].action)],
                           track, "synthetic-7")
