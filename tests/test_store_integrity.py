"""Store integrity: a missing, garbage or altered chunk is an error naming the store, array and episode; resume is
byte-identical to an uninterrupted collection, also after a crash mid-episode or a real SIGKILL."""

import os

os.environ.setdefault("SDL_VIDEODRIVER", "dummy")

import signal
import subprocess
import sys
import textwrap
from pathlib import Path

import numpy as np
import pytest
import zarr
from test_data import SHORT, fake_episode, write_hand_store

from dsafe_agents.data.collect import collect
from dsafe_agents.data.integrity import BLOCK_BYTES, stream_crc32
from dsafe_agents.data.layout import CHECKSUM_COLUMNS, CHECKSUMS
from dsafe_agents.data.store import DemoWriter, StoreCorruptError, StoreError, open_store
from dsafe_agents.data.windows import WindowDataset

DRIVERS = ["expert", "human:average"]


def files(path: Path) -> dict[str, bytes]:
    """Every file of a store, by relative path."""
    return {str(f.relative_to(path)): f.read_bytes() for f in sorted(path.rglob("*")) if f.is_file()}


@pytest.fixture
def store(tmp_path):
    """Three hand-made episodes of 70, 5 and 60 rows: the image array's 64-row chunks straddle episodes."""
    return write_hand_store(tmp_path / "c.zarr", [(1, 70), (2, 5), (3, 60)])


def test_checksums_are_recorded_per_episode_and_array(store):
    root = zarr.open_group(str(store), mode="r")
    sums = root[CHECKSUMS]
    assert sums.shape == (3, len(CHECKSUM_COLUMNS)) and sums.dtype == np.uint32
    assert list(sums.attrs["columns"]) == list(CHECKSUM_COLUMNS) and sums.attrs["algorithm"] == "crc32"
    # the recorded value is the crc32 of the episode's rows as stored: recompute one by hand
    import zlib

    assert sums[1, CHECKSUM_COLUMNS.index("state")] == zlib.crc32(root["data/state"][70:75].tobytes())
    assert len(set(sums[:, CHECKSUM_COLUMNS.index("image")].tolist())) == 3  # three different episodes
    open_store(store)  # an intact store passes every check


def test_a_deleted_chunk_is_an_error_naming_store_array_episode_and_file(store):
    (store / "data/state/c/0/0").unlink()  # all 135 rows of state, which now read as zeros
    assert not zarr.open_group(str(store), mode="r")["data/state"][:].any()
    with pytest.raises(StoreCorruptError) as e:
        open_store(store)
    msg = str(e.value)
    assert str(store) in msg and "data/state" in msg and "episodes 0, 1, 2" in msg
    assert str(store / "data/state/c/0/0") in msg and "missing" in msg
    with pytest.raises(StoreCorruptError, match="data/state"):
        WindowDataset(store, t_obs=2, t_pred=4)
    with pytest.raises(StoreCorruptError, match="data/state"):
        WindowDataset(open_store(store, verify=False), t_obs=2, t_pred=4)
    with pytest.raises(StoreCorruptError, match="data/state"):
        DemoWriter.open(store, "DSafeCarRacing-v0", {})  # resume refuses a damaged store


def test_a_deleted_image_chunk_names_the_episodes_it_held(store):
    (store / "data/image/c/1/0/0/0").unlink()  # rows 64..127: the end of episode 0, all of 1, most of 2
    with pytest.raises(StoreCorruptError, match=r"data/image of episodes 0, 1, 2 .*episode 0: rows 0\.\.69"):
        open_store(store)
    open_store(store, verify=["state", "action"])  # only the named arrays' rows are read
    ds = WindowDataset(store, t_obs=2, t_pred=4)  # a dataset without images does not need them
    assert len(ds) == 135
    with pytest.raises(StoreCorruptError, match="data/image"):
        WindowDataset(store, t_obs=2, t_pred=4, include_images=True)
    with pytest.raises(StoreCorruptError, match="data/image"):
        WindowDataset(store, t_obs=2, t_pred=4, include_images=True, images_in_memory=True)
    # an episode whose rows the chunk did not hold is still usable on its own
    with pytest.raises(StoreCorruptError, match="data/image of episode 1 "):
        WindowDataset(store, t_obs=2, t_pred=4, episodes=[1], include_images=True)


@pytest.mark.parametrize("damage", ["garbage", "truncated", "empty"])
def test_a_chunk_that_does_not_decode_is_named(store, damage):
    chunk = store / "data/image/c/0/0/0/0"
    good = chunk.read_bytes()
    chunk.write_bytes({"garbage": b"\x07not blosc\x00" * 9, "truncated": good[: len(good) // 2], "empty": b""}[damage])
    with pytest.raises(StoreCorruptError) as e:
        open_store(store)
    msg = str(e.value)
    assert str(chunk) in msg and "data/image" in msg and "cannot be decoded" in msg and "episode 0" in msg
    with pytest.raises(StoreCorruptError, match="cannot be decoded"):
        WindowDataset(store, t_obs=2, t_pred=4, include_images=True)
    # a dataset built before the damage names the file on the read that meets it
    chunk.write_bytes(good)
    ds = WindowDataset(store, t_obs=2, t_pred=4, include_images=True)
    chunk.write_bytes(b"")
    with pytest.raises(StoreCorruptError, match="cannot be decoded"):
        ds[3]


def test_a_meta_chunk_that_does_not_decode_is_named(store):
    (store / "meta/episode_ends/c/0").write_bytes(b"\x01\x02garbage")
    with pytest.raises(StoreCorruptError, match=r"chunk file .*meta/episode_ends/c/0 of meta/episode_ends cannot be "
                                                r"decoded.* \(episodes 0\.\.2\)"):
        open_store(store, verify=False)


def test_altered_rows_and_meta_fail_their_checksums(store):
    root = zarr.open_group(str(store), mode="r+")
    root["data/sdf"][72] = 1e6  # a valid chunk with another value: decodes, but episode 1 changed
    with pytest.raises(StoreCorruptError, match=r"data/sdf of episode 1 fails its crc32 checksum \(episode 1: rows "
                                                r"70\.\.74\)"):
        open_store(store)
    root["data/sdf"][72] = 72.0
    open_store(store)
    root["meta/episode_seeds"][2] = 99
    with pytest.raises(StoreCorruptError, match=r"meta/\* of episode 2 "):
        open_store(store, verify=False)  # meta entries are checked at every open
    root["meta/episode_seeds"][2] = 3
    (store / "meta/episode_checksums/c/0/0").unlink()
    with pytest.raises(StoreCorruptError, match="episode_checksums/c/0/0 missing"):
        open_store(store, verify=False)


def test_verify_argument_and_old_versions(store):
    with pytest.raises(ValueError, match="verify must be"):
        open_store(store, verify="image")
    with pytest.raises(ValueError, match="verify must be"):
        open_store(store, verify=["pixels"])
    root = zarr.open_group(str(store), mode="r+")
    root.attrs["format_version"] = 1
    with pytest.raises(StoreError, match="version 1 stores have no integrity checksums: `dsafe convert"):
        open_store(store)


def test_streamed_checksums_span_blocks_and_chunks(store, monkeypatch):
    """Blocks smaller than an episode and chunks shared by episodes give the same crc32 as one read."""
    import dsafe_agents.data.integrity as integrity

    root = zarr.open_group(str(store), mode="r")
    ranges = np.array([[0, 70], [70, 75], [75, 135]])
    whole = stream_crc32(root, "data/image", ranges)
    monkeypatch.setattr(integrity, "BLOCK_BYTES", 1)  # one chunk (64 rows) a block
    np.testing.assert_array_equal(stream_crc32(root, "data/image", ranges), whole)
    np.testing.assert_array_equal(stream_crc32(root, "data/image", ranges[[0, 2]]), whole[[0, 2]])
    np.testing.assert_array_equal(whole, root[CHECKSUMS][:, CHECKSUM_COLUMNS.index("image")])
    assert BLOCK_BYTES > 96 * 96 * 3 * 64


def _clean(tmp_path) -> dict[str, bytes]:
    path = tmp_path / "clean.zarr"
    collect(path, DRIVERS, 4, seed=100, env_kwargs=SHORT, progress=False)
    return files(path)


def _interrupt_after(n: int):
    done = []

    def hook(ep, kept):
        done.append(ep.seed)
        if len(done) == n:
            raise KeyboardInterrupt

    return hook


def test_resume_after_an_interrupt_or_a_crash_mid_episode_is_byte_identical(tmp_path):
    clean = _clean(tmp_path)
    path = tmp_path / "resumed.zarr"
    with pytest.raises(KeyboardInterrupt):
        collect(path, DRIVERS, 4, seed=100, env_kwargs=SHORT, progress=False, on_episode=_interrupt_after(2))
    # a crash in the middle of the third episode's write: some arrays got rows (more than the two episodes still to
    # come write over), some meta entries, no commit
    root = zarr.open_group(str(path), mode="r+")
    for name, rows in (("image", 100), ("state", 200), ("action", 3), ("collision", 7)):
        part = fake_episode(7, rows, 0).data[name].copy()
        if name == "collision":
            part[:] = True
        root[f"data/{name}"].append(part, axis=0)
    root["meta/episode_seeds"].append(np.array([102]))
    root[CHECKSUMS].append(np.ones((1, len(CHECKSUM_COLUMNS)), np.uint32), axis=0)
    assert open_store(path)["meta/episode_ends"].shape == (2,)  # readers see the two finished episodes
    summary = collect(path, DRIVERS, 4, seed=100, env_kwargs=SHORT, progress=False)
    assert summary["kept"] == 2 and summary["episodes"] == 4
    resumed = files(path)
    assert sorted(resumed) == sorted(clean)
    assert [k for k in clean if clean[k] != resumed[k]] == []


KILLER = textwrap.dedent("""
    import os, signal, sys
    os.environ.setdefault("SDL_VIDEODRIVER", "dummy")
    import numpy as np
    from dsafe_agents.data import store
    from dsafe_agents.data.collect import collect

    append = store.DemoWriter.append

    def dying_append(self, episode, driver, segment):
        if self.n_episodes == 2:  # the third episode: write its image and state rows five times over, then die
            for name in ("image", "state"):
                rows = np.concatenate([episode.data[name]] * 5)
                self.root[f"data/{name}"].append(np.asarray(rows, dtype=store.DATA_ARRAYS[name][0]), axis=0)
            os.kill(os.getpid(), signal.SIGKILL)
        append(self, episode, driver, segment)

    store.DemoWriter.append = dying_append
    collect(sys.argv[1], ["expert", "human:average"], 4, seed=100, env_kwargs={"max_episode_steps": 40},
            progress=False)
""")


def test_resume_after_sigkill_mid_episode_is_byte_identical(tmp_path):
    clean = _clean(tmp_path)
    path = tmp_path / "killed.zarr"
    proc = subprocess.run([sys.executable, "-c", KILLER, str(path)], capture_output=True, text=True, timeout=300)
    assert proc.returncode == -signal.SIGKILL, proc.stderr
    root = open_store(path)
    assert root["meta/episode_ends"].shape == (2,) and root["data/state"].shape[0] == 80 + 5 * 40  # rows past it
    collect(path, DRIVERS, 4, seed=100, env_kwargs=SHORT, progress=False)
    killed = files(path)
    assert sorted(killed) == sorted(clean)
    assert [k for k in clean if clean[k] != killed[k]] == []
