"""Zarr v2 stores for zarr 2 / diffusion_policy: on-disk format, integrity in v2, `dsafe convert` round trips."""

import os

os.environ.setdefault("SDL_VIDEODRIVER", "dummy")

import json
from pathlib import Path

import numcodecs
import numpy as np
import pytest
import zarr
from test_data import SHORT, fake_episode
from test_store_integrity import files

from dsafe_agents.cli import main
from dsafe_agents.data.convert import convert_store
from dsafe_agents.data.layout import CHECKSUM_COLUMNS, CHECKSUMS, DATA_ARRAYS, META_ARRAYS
from dsafe_agents.data.store import DemoWriter, StoreCorruptError, StoreError, open_store


def zjson(path: Path) -> dict:
    return json.loads(path.read_text())


def arrays(path: Path) -> dict[str, np.ndarray]:
    root = zarr.open_group(str(path), mode="r")
    names = [f"data/{n}" for n in DATA_ARRAYS] + [f"meta/{n}" for n in META_ARRAYS] + [CHECKSUMS]
    return {n: root[n][:] for n in names}


def assert_same_arrays(a: dict, b: dict) -> None:
    assert sorted(a) == sorted(b)
    for k in a:
        assert a[k].dtype == b[k].dtype and a[k].shape == b[k].shape, k
        np.testing.assert_array_equal(a[k], b[k], err_msg=k)


@pytest.fixture(scope="module")
def v2_store(tmp_path_factory):
    out = tmp_path_factory.mktemp("v2") / "v2.zarr"
    rc = main(["collect", "--drivers", "expert,human:novice", "--episodes", "2", "--out", str(out),
               "--env-kwargs", json.dumps(SHORT), "--zarr-format", "2", "--no-progress"])
    assert rc == 0
    return out


def test_collect_zarr_format_2_writes_the_zarr_2_layout_on_disk(v2_store):
    p = v2_store
    assert not list(p.rglob("zarr.json"))  # no Zarr v3 metadata anywhere
    for group in (p, p / "data", p / "meta"):
        assert zjson(group / ".zgroup") == {"zarr_format": 2}
    attrs = zjson(p / ".zattrs")
    assert attrs["format"] == "dsafe-demos" and attrs["format_version"] == 2 and attrs["env_kwargs"] == SHORT
    ends = zarr.open_group(str(p), mode="r")["meta/episode_ends"][:]
    np.testing.assert_array_equal(ends, [40, 80])
    dtypes = {"image": "|u1", "state": "<f4", "action": "<f4", "sdf": "<f4", "on_road": "|b1", "collision": "|b1"}
    for name, (_, shape, chunk) in DATA_ARRAYS.items():
        meta = zjson(p / "data" / name / ".zarray")
        assert meta["zarr_format"] == 2 and meta["dtype"] == dtypes[name] and meta["order"] == "C"
        assert meta["shape"] == [80, *shape]  # exactly episode_ends[-1] rows, time first (ReplayBuffer asserts it)
        assert meta["chunks"] == [chunk, *shape] and meta["dimension_separator"] == "." and meta["filters"] is None
        assert meta["compressor"] == {"id": "blosc", "cname": "zstd", "clevel": 3, "shuffle": 2, "blocksize": 0}
    assert (p / "data/image/0.0.0.0").is_file() and (p / "data/image/1.0.0.0").is_file()
    assert (p / "data/state/0.0").is_file() and (p / "data/sdf/0").is_file()
    ends_meta = zjson(p / "meta/episode_ends/.zarray")
    assert ends_meta["dtype"] == "<i8" and ends_meta["shape"] == [2]
    assert numcodecs.get_codec(ends_meta["compressor"]) is not None  # a codec zarr 2 knows
    sums = zjson(p / "meta/episode_checksums/.zarray")
    assert sums["dtype"] == "<u4" and sums["shape"] == [2, len(CHECKSUM_COLUMNS)]
    assert zjson(p / "meta/episode_checksums/.zattrs")["columns"] == list(CHECKSUM_COLUMNS)
    # what zarr 2 reads: the chunk bytes decoded by the codec its .zarray names, without zarr 3
    meta = zjson(p / "data/state/.zarray")
    raw = numcodecs.get_codec(meta["compressor"]).decode((p / "data/state/0.0").read_bytes())
    chunk = np.frombuffer(raw, dtype=meta["dtype"]).reshape(meta["chunks"])
    np.testing.assert_array_equal(chunk[:80], zarr.open_group(str(p), mode="r")["data/state"][:])
    assert open_store(p)["data/state"].shape == (80, 5)  # and it is a checked dsafe store


def test_v2_stores_are_checked_and_resumed_like_v3(v2_store, tmp_path, capsys):
    p = tmp_path / "v2.zarr"
    p.mkdir()
    for f, data in files(v2_store).items():
        (p / f).parent.mkdir(parents=True, exist_ok=True)
        (p / f).write_bytes(data)
    base = ["collect", "--drivers", "expert,human:novice", "--out", str(p), "--env-kwargs", json.dumps(SHORT),
            "--no-progress"]
    assert main([*base, "--episodes", "3", "--zarr-format", "3"]) == 2  # no silent format switch
    assert "is a Zarr v2 store; refusing" in capsys.readouterr().err
    assert main([*base, "--episodes", "3"]) == 0  # an existing store keeps its format
    assert zjson(p / "data/state/.zarray")["shape"] == [120, 5]
    chunk = p / "data/state/0.0"
    chunk.unlink()
    with pytest.raises(StoreCorruptError, match=r"data/state of episodes 0, 1, 2 .*data/state/0\.0 missing"):
        open_store(p)
    (p / "data/image/1.0.0.0").write_bytes(b"\x00" * 40)
    with pytest.raises(StoreCorruptError, match=r"chunk file .*data/image/1\.0\.0\.0 of data/image cannot be decoded"):
        open_store(p, verify=["image"])


def test_convert_round_trip_keeps_every_array_and_is_checked(v2_store, tmp_path, capsys):
    v3 = tmp_path / "v3.zarr"
    assert main(["convert", "--zarr-format", "3", str(v2_store), str(v3)]) == 0
    assert "2 episodes, 80 rows, Zarr v2 -> v3" in capsys.readouterr().out
    assert zarr.open_group(str(v3), mode="r").metadata.zarr_format == 3
    assert_same_arrays(arrays(v2_store), arrays(v3))
    assert dict(zarr.open_group(str(v3), mode="r").attrs) == dict(zarr.open_group(str(v2_store), mode="r").attrs)
    back = tmp_path / "back.zarr"
    assert main(["convert", "--zarr-format", "2", str(v3), str(back)]) == 0
    assert_same_arrays(arrays(v2_store), arrays(back))
    assert files(back) == files(v2_store)  # v2 -> v3 -> v2 gives the same files
    again = tmp_path / "again.zarr"
    convert_store(back, again, zarr_format=3)
    assert files(again) == files(v3)
    root = open_store(v3)
    assert [root[f"data/{n}"].chunks[0] for n in DATA_ARRAYS] == [c for _, _, c in DATA_ARRAYS.values()]


def test_convert_refuses_a_taken_path_and_a_damaged_source(v2_store, tmp_path, capsys):
    taken = tmp_path / "taken.zarr"
    taken.mkdir()
    (taken / "keep.txt").write_text("keep me")
    assert main(["convert", "--zarr-format", "3", str(v2_store), str(taken)]) == 2
    assert capsys.readouterr().err.startswith("dsafe convert: ") and (taken / "keep.txt").read_text() == "keep me"
    assert main(["convert", "--zarr-format", "3", str(tmp_path / "missing.zarr"), str(tmp_path / "x.zarr")]) == 2
    assert "no demonstration store" in capsys.readouterr().err
    with pytest.raises(SystemExit):
        main(["convert", str(v2_store), str(tmp_path / "y.zarr")])  # --zarr-format is required
    capsys.readouterr()

    src = tmp_path / "src.zarr"
    w = DemoWriter.open(src, "DSafeCarRacing-v0", {})
    w.driver_index("fake", {})
    w.collection_index({"source": "hand-made"})
    w.append(fake_episode(1, 70, 0), driver=0, segment=0)
    (src / "data/image/c/1/0/0/0").unlink()
    out = tmp_path / "out.zarr"
    assert main(["convert", "--zarr-format", "2", str(src), str(out)]) == 2
    err = capsys.readouterr().err
    assert "data/image of episode 0 fails its crc32 checksum" in err and str(src) in err
    assert sorted(p.name for p in tmp_path.iterdir()) == ["src.zarr", "taken.zarr"]  # nothing half written


def test_convert_upgrades_a_version_1_store(tmp_path):
    src = tmp_path / "old.zarr"
    w = DemoWriter.open(src, "DSafeCarRacing-v0", {"num_obstacles": 2})
    w.driver_index("fake", {})
    w.collection_index({"source": "hand-made"})
    w.append(fake_episode(1, 70, 0), driver=0, segment=0)
    w.append(fake_episode(2, 9, 70), driver=0, segment=0)
    want = arrays(src)
    root = zarr.open_group(str(src), mode="r+")  # a version 1 store: the same layout without checksums
    del root[CHECKSUMS]
    root.attrs["format_version"] = 1
    with pytest.raises(StoreError, match="dsafe convert"):
        open_store(src)
    with pytest.raises(StoreError, match="format version 1"):
        DemoWriter.open(src, "DSafeCarRacing-v0", {"num_obstacles": 2})
    new = tmp_path / "new.zarr"
    s = convert_store(src, new, zarr_format=3)
    assert (s["from_version"], s["to_version"], s["episodes"], s["rows"]) == (1, 2, 2, 79)
    assert_same_arrays(want, arrays(new))  # checksums computed from the rows equal those written with them
    assert open_store(new).attrs["env_kwargs"] == {"num_obstacles": 2}
