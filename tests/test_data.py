"""Demonstration stores: layout readable with plain zarr, crash-safe resume, curation, refusals, exact windows."""

import os

os.environ.setdefault("SDL_VIDEODRIVER", "dummy")

import json
import re

import numpy as np
import pytest
import torch
import zarr

from dsafe_agents.data.collect import collect
from dsafe_agents.data.rollout import Episode
from dsafe_agents.data.store import FORMAT_VERSION, DemoWriter, StoreError, open_store
from dsafe_agents.data.windows import WindowDataset, split_episodes

SHORT = {"max_episode_steps": 40}  # short episodes keep these tests fast


def fake_episode(seed: int, length: int, start: int) -> Episode:
    """Rows whose values encode their global row index ``start + t`` (state = row, action = (row, -row))."""
    rows = np.arange(start, start + length, dtype=np.float32)
    ep = Episode(seed=seed, driver="fake", steps=length)
    ep.data = {
        "image": np.broadcast_to((rows % 256).astype(np.uint8)[:, None, None, None], (length, 96, 96, 3)).copy(),
        "state": np.repeat(rows[:, None], 5, axis=1) + np.arange(5, dtype=np.float32) / 10,
        "action": np.stack([rows, -rows], axis=1),
        "sdf": rows,
        "on_road": np.ones(length, bool),
        "collision": np.zeros(length, bool),
    }
    return ep


def write_hand_store(path, episodes: list[tuple[int, int]]):
    """A store of hand-made episodes ``(seed, length)``, one after another; returns ``path``."""
    w = DemoWriter.open(path, "DSafeCarRacing-v0", {})
    d = w.driver_index("fake", {})
    seg = w.collection_index({"source": "hand-made"})
    start = 0
    for seed, length in episodes:
        w.append(fake_episode(seed, length, start), driver=d, segment=seg)
        start += length
    return path


@pytest.fixture
def hand_store(tmp_path):
    """Episodes of 3 and 5 steps: rows 0-2 and 3-7."""
    return write_hand_store(tmp_path / "hand.zarr", [(10, 3), (11, 5)])


def test_store_opens_with_plain_zarr_in_the_replay_buffer_layout(hand_store):
    root = zarr.open_group(str(hand_store), mode="r")
    assert root.metadata.zarr_format == 3
    assert root["meta/episode_ends"].dtype == np.int64
    np.testing.assert_array_equal(root["meta/episode_ends"][:], [3, 8])
    expect = {"image": ((8, 96, 96, 3), np.uint8), "state": ((8, 5), np.float32), "action": ((8, 2), np.float32),
              "sdf": ((8,), np.float32), "on_road": ((8,), np.bool_), "collision": ((8,), np.bool_)}
    for name, (shape, dtype) in expect.items():
        arr = root[f"data/{name}"]
        assert arr.shape == shape and arr.dtype == dtype
        assert arr.chunks[1:] == shape[1:]  # chunked along time only
        assert arr.compressors  # compressed
    attrs = dict(root.attrs)
    assert attrs["format_version"] == FORMAT_VERSION and attrs["env_id"] == "DSafeCarRacing-v0"
    np.testing.assert_array_equal(root["meta/episode_seeds"][:], [10, 11])
    assert attrs["drivers"][0]["name"] == "fake"


def test_windows_and_padding_are_exact(hand_store):
    ds = WindowDataset(hand_store, t_obs=3, t_pred=4)
    assert len(ds) == 8
    s = ds[3]  # episode 1, t = 0 (global row 3)
    assert (s["episode"], s["t"]) == (1, 0)
    np.testing.assert_array_equal(s["state"][:, 0], [3, 3, 3])  # s_0 repeated before the start
    np.testing.assert_array_equal(s["past_action"][:, 0], [3, 3, 3])  # a_0 repeated
    np.testing.assert_array_equal(s["future_action"][:, 0], [3, 4, 5, 6])
    np.testing.assert_array_equal(s["future_action"][:, 1], [-3, -4, -5, -6])
    np.testing.assert_array_equal(s["future_state"][:, 0], [4, 5, 6, 7])
    s = ds[5]  # episode 1, t = 2
    np.testing.assert_array_equal(s["state"][:, 0], [3, 4, 5])
    np.testing.assert_array_equal(s["past_action"][:, 0], [3, 3, 4])  # a_{t-3}..a_{t-1}, padded with a_0
    np.testing.assert_array_equal(s["future_action"][:, 0], [5, 6, 7, 7])  # last action repeated
    np.testing.assert_array_equal(s["future_state"][:, 0], [6, 7, 7, 7])  # last state repeated
    s = ds[2]  # episode 0, t = 2: the last step; nothing leaks from episode 1
    np.testing.assert_array_equal(s["future_action"][:, 0], [2, 2, 2, 2])
    np.testing.assert_array_equal(s["future_state"][:, 0], [2, 2, 2, 2])
    np.testing.assert_allclose(s["state"][0].numpy(), [0, 0.1, 0.2, 0.3, 0.4], atol=1e-6)
    assert s["state"].dtype == torch.float32 and s["state"].shape == (3, 5)
    with pytest.raises(IndexError):
        ds[8]
    with pytest.raises(IndexError):
        ds[-9]


def test_window_latents_images_and_episode_selection(hand_store):
    latents = np.arange(8 * 2, dtype=np.float32).reshape(8, 2)
    ds = WindowDataset(hand_store, t_obs=2, t_pred=1, episodes=[1], latents=latents, include_images=True)
    assert len(ds) == 5
    s = ds[0]
    assert (s["episode"], s["t"]) == (1, 0)
    np.testing.assert_array_equal(s["latent"].numpy(), latents[[3, 3]])
    assert s["image"].dtype == torch.uint8 and s["image"].shape == (2, 96, 96, 3)
    np.testing.assert_array_equal(ds[4]["image"][:, 0, 0, 0], [6, 7])
    mem = WindowDataset(hand_store, t_obs=2, t_pred=1, episodes=[1], include_images=True, images_in_memory=True)
    np.testing.assert_array_equal(mem[4]["image"].numpy(), ds[4]["image"].numpy())
    batch = next(iter(torch.utils.data.DataLoader(ds, batch_size=5)))
    assert batch["future_action"].shape == (5, 1, 2)
    with pytest.raises(ValueError, match="latents must have shape"):
        WindowDataset(hand_store, 2, 1, latents=latents[:5])
    with pytest.raises(ValueError, match="out of range"):
        WindowDataset(hand_store, 2, 1, episodes=[2])
    with pytest.raises(ValueError, match="t_obs"):
        WindowDataset(hand_store, 0, 1)


def test_stats_are_over_the_selected_episodes(hand_store):
    st = WindowDataset(hand_store, 2, 2, episodes=[1]).stats()
    rows = np.arange(3, 8, dtype=np.float32)
    np.testing.assert_allclose(st["action"]["mean"], [rows.mean(), -rows.mean()])
    np.testing.assert_allclose(st["action"]["std"], [rows.std(), rows.std()], rtol=1e-6)
    np.testing.assert_allclose(st["state"]["min"], 3 + np.arange(5) / 10, rtol=1e-6)
    np.testing.assert_allclose(st["state"]["max"], 7 + np.arange(5) / 10, rtol=1e-6)


def test_split_episodes():
    train, val = split_episodes(20, 0.1, seed=0)
    assert len(val) == 2 and sorted(train + val) == list(range(20))
    assert split_episodes(20, 0.1, seed=0) == (train, val)
    assert split_episodes(20, 0.1, seed=1) != (train, val)
    assert split_episodes(1, 0.5) == ([0], [])
    with pytest.raises(ValueError):
        split_episodes(0)
    with pytest.raises(ValueError):
        split_episodes(10, 1.0)


def _snapshot(path):
    root = zarr.open_group(str(path), mode="r")
    return json.dumps(dict(root.attrs), sort_keys=True), root["data/action"][:].copy(), root["meta/episode_ends"][:]


def test_refuses_other_env_config_version_and_foreign_content(hand_store, tmp_path):
    before = _snapshot(hand_store)
    with pytest.raises(StoreError, match="refusing to append"):
        DemoWriter.open(hand_store, "DSafeCarRacing-v0", {"num_obstacles": 2})
    with pytest.raises(StoreError, match="refusing to append"):
        collect(hand_store, ["expert"], 1, env_kwargs={"num_obstacles": 2}, progress=False)
    after = _snapshot(hand_store)
    assert before[0] == after[0]
    np.testing.assert_array_equal(before[1], after[1])
    np.testing.assert_array_equal(before[2], after[2])

    root = zarr.open_group(str(hand_store), mode="r+")
    root.attrs["format_version"] = FORMAT_VERSION + 1
    with pytest.raises(StoreError, match="format version"):
        DemoWriter.open(hand_store, "DSafeCarRacing-v0", {})
    with pytest.raises(StoreError, match="format version"):
        WindowDataset(hand_store, 1, 1)

    other = tmp_path / "other.zarr"
    zarr.open_group(str(other), mode="w").create_array("x", shape=(3,), dtype="int32")
    with pytest.raises(StoreError, match="not a dsafe demonstration store"):
        DemoWriter.open(other, "DSafeCarRacing-v0", {})
    assert list(zarr.open_group(str(other), mode="r").array_keys()) == ["x"]

    folder = tmp_path / "notes"
    folder.mkdir()
    (folder / "todo.txt").write_text("keep me")
    with pytest.raises(StoreError):
        DemoWriter.open(folder, "DSafeCarRacing-v0", {})
    assert (folder / "todo.txt").read_text() == "keep me"
    with pytest.raises(FileNotFoundError):
        open_store(tmp_path / "missing.zarr")


def test_interrupted_collection_keeps_finished_episodes_and_resumes(tmp_path):
    path = tmp_path / "demo.zarr"
    done = []

    def interrupt_after_two(ep, kept):
        done.append(ep.seed)
        if len(done) == 2:
            raise KeyboardInterrupt

    with pytest.raises(KeyboardInterrupt):
        collect(path, ["expert", "human:average"], 4, seed=100, env_kwargs=SHORT, progress=False,
                on_episode=interrupt_after_two)
    root = open_store(path)
    np.testing.assert_array_equal(root["meta/episode_seeds"][:], [100, 101])
    first = root["data/action"][:].copy()
    summary = collect(path, ["expert", "human:average"], 4, seed=100, env_kwargs=SHORT, progress=False)
    assert summary["kept"] == 2 and summary["episodes"] == 4
    root = open_store(path)
    np.testing.assert_array_equal(root["meta/episode_seeds"][:], [100, 101, 102, 103])
    np.testing.assert_array_equal(root["meta/episode_driver"][:], [0, 1, 0, 1])
    np.testing.assert_array_equal(root["data/action"][: len(first)], first)  # finished episodes untouched
    assert root["meta/episode_ends"][-1] == root["data/action"].shape[0] == 4 * 40
    names = [d["name"] for d in root.attrs["drivers"]]
    assert names == ["expert", "human:average"] and root.attrs["drivers"][1]["params"]["preset"] == "average"
    # run again: nothing to do, nothing changes
    assert collect(path, ["expert", "human:average"], 4, seed=100, env_kwargs=SHORT, progress=False)["kept"] == 0


def test_collection_on_two_worker_processes_writes_the_same_store(tmp_path):
    from dsafe_agents.drivers import CallableDriver
    from dsafe_agents.executors import make_executor

    drivers = ["expert", "human:average"]
    collect(tmp_path / "local.zarr", drivers, 3, seed=100, env_kwargs=SHORT, progress=False)
    s = collect(tmp_path / "pool.zarr", drivers, 3, seed=100, env_kwargs=SHORT, progress=False,
                executor=make_executor("processes", workers=2))
    assert s["kept"] == 3 and s["attempts"] == 3
    local, pool = open_store(tmp_path / "local.zarr"), open_store(tmp_path / "pool.zarr")
    for name in ("data/image", "data/state", "data/action", "data/sdf", "meta/episode_ends", "meta/episode_seeds",
                 "meta/episode_driver"):
        np.testing.assert_array_equal(pool[name][:], local[name][:], err_msg=name)
    # a driver that cannot be pickled is refused before the store is made
    with pytest.raises(ValueError, match="cannot be sent to processes workers"):
        collect(tmp_path / "lambda.zarr", [CallableDriver(lambda o: [0.0, 0.1], name="lambda")], 1,
                env_kwargs=SHORT, progress=False, executor="processes")
    assert not (tmp_path / "lambda.zarr").exists()


def test_a_crash_mid_episode_write_is_trimmed_on_reopen(hand_store):
    w = DemoWriter.open(hand_store, "DSafeCarRacing-v0", {})
    partial = fake_episode(12, 4, 8).data
    for name in ("image", "state", "action"):  # the process dies after writing some arrays of an episode
        w.root[f"data/{name}"].append(partial[name], axis=0)
    root = open_store(hand_store)  # readers see the finished episodes only
    np.testing.assert_array_equal(root["meta/episode_ends"][:], [3, 8])
    assert len(WindowDataset(root, 1, 1)) == 8
    w = DemoWriter.open(hand_store, "DSafeCarRacing-v0", {})
    assert w.root["data/image"].shape[0] == 8 and w.root["data/sdf"].shape[0] == 8
    w.append(fake_episode(12, 4, 8), driver=0, segment=0)
    root = open_store(hand_store)
    np.testing.assert_array_equal(root["meta/episode_ends"][:], [3, 8, 12])
    np.testing.assert_array_equal(root["data/action"][8:, 0], [8, 9, 10, 11])


def test_only_safe_drops_unsafe_episodes(tmp_path):
    from dsafe_agents.drivers import CallableDriver

    # steers hard left on odd seeds (leaves the road), drives straight and slowly otherwise
    class Sometimes(CallableDriver):
        def reset(self, env, seed=None):
            self.bad = seed % 2 == 1

    drv = Sometimes(lambda o: [-1.0, 1.0], name="sometimes")
    drv.fn = lambda o: [-1.0, 1.0] if drv.bad else [0.0, 0.1]
    path = tmp_path / "safe.zarr"
    s = collect(path, [drv], 2, seed=0, only_safe=True, env_kwargs={"max_episode_steps": 30}, progress=False)
    assert s["kept"] == 2 and s["dropped"] >= 1
    root = open_store(path)
    assert np.all(root["meta/episode_seeds"][:] % 2 == 0)
    assert not np.any(root["meta/episode_off_road_steps"][:])


def test_off_nominal_starts_record_recoveries_from_a_standstill_near_a_hazard(tmp_path):
    import gymnasium as gym

    from dsafe_agents.data.starts import off_nominal_starts

    path = tmp_path / "recoveries.zarr"
    s = collect(path, ["expert"], 3, seed=5000, starts="off_nominal", max_steps=12, progress=False)
    assert s["kept"] == 3 and s["steps"] == 36  # every episode ends after max_steps
    root = open_store(path)
    env = gym.make("DSafeCarRacing-v0")
    for k, (seed, end) in enumerate(zip(root["meta/episode_seeds"][:], root["meta/episode_ends"][:], strict=True)):
        pose = off_nominal_starts(env, int(seed), 1, kind_offset=k)[0]["pose"]
        first = root["data/state"][end - 12]
        np.testing.assert_allclose(first[:2], pose[:2], atol=1e-3)  # the episode starts at the attempt's pose
        assert np.linalg.norm(first[3:5]) < 1e-6  # at a standstill
    env.close()
    with pytest.raises(ValueError, match="starts must be one of"):
        collect(tmp_path / "x.zarr", ["expert"], 1, starts="anywhere", progress=False)


def test_nan_driver_during_collection_leaves_the_store_as_it_was(hand_store):
    from dsafe_agents.drivers import CallableDriver

    before = _snapshot(hand_store)
    with pytest.raises(ValueError, match="driver 'nan' returned a non-finite action"):
        collect(hand_store, [CallableDriver(lambda o: [np.nan, 0.0], name="nan")], 1, progress=False)
    np.testing.assert_array_equal(before[2], _snapshot(hand_store)[2])


def test_dsafe_collect_command(tmp_path, capsys):
    from dsafe_agents.cli import main

    out = tmp_path / "cli.zarr"
    rc = main(["collect", "--drivers", "human:careful,human:distracted", "--episodes", "2", "--out", str(out),
               "--env-kwargs", json.dumps(SHORT), "--no-progress"])
    assert rc == 0
    assert "kept 2 new episodes" in capsys.readouterr().out
    assert open_store(out)["meta/episode_ends"].shape == (2,)
    rc = main(["collect", "--drivers", "expert", "--episodes", "1", "--out", str(out), "--no-progress"])
    err = capsys.readouterr().err
    assert rc == 2 and err.startswith("dsafe collect: ") and "refusing to append" in err


@pytest.mark.parametrize("argv, message", [
    (["--env-kwargs", "{num_obstacles: 3}"], "--env-kwargs must be a JSON object"),
    (["--env-kwargs", "[3]"], "--env-kwargs must be a JSON object"),
    (["--env-kwargs", '{"num_obstacle": 3}'], r"cannot make env 'DSafeCarRacing-v0' with kwargs \{'num_obstacle': 3\}"),
    (["--env-kwargs", '{"num_obstacles": -1}'], r"num_obstacles=-1 is out of range"),
    (["--env-id", "NoSuchEnv-v0"], "cannot make env 'NoSuchEnv-v0'"),
    (["--episodes", "0"], "episodes must be an integer >= 1, got 0"),
    (["--seed", "-1"], "seed must be an integer >= 0, got -1"),
    (["--max-attempts", "0"], "max_attempts must be an integer >= 1, got 0"),
])
def test_bad_collect_arguments_exit_2_and_create_nothing(tmp_path, capsys, argv, message):
    from dsafe_agents.cli import main

    out = tmp_path / "new" / "demo.zarr"
    rc = main(["collect", "--episodes", "1", "--out", str(out), "--no-progress",
               "--env-kwargs", json.dumps(SHORT), *argv])
    err = capsys.readouterr().err
    assert rc == 2 and err.startswith("dsafe collect: ")
    assert re.search(message, err), err
    assert list(tmp_path.iterdir()) == []  # not even the parent folder


def test_a_mistyped_env_kwarg_does_not_block_the_corrected_command(tmp_path, hand_store, capsys):
    from dsafe_agents.cli import main

    out = tmp_path / "demo.zarr"
    typo = {**SHORT, "num_obstcles": 2}
    assert main(["collect", "--episodes", "1", "--out", str(out), "--no-progress", "--env-kwargs",
                 json.dumps(typo)]) == 2
    assert not out.exists()
    assert main(["collect", "--episodes", "1", "--out", str(out), "--no-progress", "--env-kwargs",
                 json.dumps({**SHORT, "num_obstacles": 2})]) == 0
    assert open_store(out).attrs["env_kwargs"] == {**SHORT, "num_obstacles": 2}
    # into an existing store, a bad argument changes nothing either
    before = {f: f.read_bytes() for f in sorted(hand_store.rglob("*")) if f.is_file()}
    assert main(["collect", "--episodes", "3", "--out", str(hand_store), "--no-progress", "--env-kwargs",
                 json.dumps(typo)]) == 2
    assert {f: f.read_bytes() for f in sorted(hand_store.rglob("*")) if f.is_file()} == before
    capsys.readouterr()


def test_collect_refuses_an_out_path_that_cannot_be_a_store(tmp_path):
    afile = tmp_path / "notes.txt"
    afile.write_text("keep me")
    with pytest.raises(ValueError, match="is a file"):
        collect(afile, ["expert"], 1, env_kwargs=SHORT, progress=False)
    with pytest.raises(ValueError, match="which is a file"):
        collect(afile / "demo.zarr", ["expert"], 1, env_kwargs=SHORT, progress=False)
    with pytest.raises(ValueError, match="zarr_format must be one of"):
        collect(tmp_path / "x.zarr", ["expert"], 1, env_kwargs=SHORT, progress=False, zarr_format=4)
    assert sorted(p.name for p in tmp_path.iterdir()) == ["notes.txt"] and afile.read_text() == "keep me"
