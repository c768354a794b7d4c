"""The start-state benchmark: off-nominal standstill starts, and the copilot driving alone from them."""

import json
import math
from collections import Counter

import gymnasium as gym
import numpy as np
import pytest

import dsafe_env  # noqa: F401
from dsafe_agents.data import starts as st
from dsafe_agents.evaluation import start_states as ss
from dsafe_agents.evaluation.sweeps import SweepOptions

SEED = 200_000


@pytest.fixture(scope="module")
def env():
    e = gym.make("DSafeCarRacing-v0")
    yield e
    e.close()


@pytest.fixture(scope="module")
def starts(env):
    return st.off_nominal_starts(env, SEED, 12)


def test_starts_keep_their_v_and_angle_ranges_and_mix_the_kinds_evenly(env, starts):
    u = env.unwrapped
    assert Counter(s["kind"] for s in starts) == {"obstacle": 4, "edge": 4, "angled": 4}
    for s in starts:
        xy = np.array(s["pose"][:2])
        assert st.SDF_RANGE[0] <= s["sdf"] <= st.SDF_RANGE[1] and s["sdf"] == pytest.approx(u.certificate.value(xy))
        assert abs(s["angle_deg"]) <= 60 + 1e-9
        if s["kind"] == "angled":
            assert abs(s["angle_deg"]) >= 30 - 1e-9
        if s["kind"] == "obstacle":  # in line with a block, on its approach side, within the V range of its face
            near = min(u.obstacles, key=lambda o: float(o.signed_distance(xy)))
            ahead = np.dot(near.center - xy, [np.cos(near.heading), np.sin(near.heading)])
            assert ahead > near.length / 2 and near.signed_distance(xy) <= u.config["collision_margin"] + 3 + 1e-6
        if s["kind"] == "edge":  # within 3 units of the road's edge
            lateral = np.min(np.linalg.norm(u.track_centerline - xy, axis=1))
            assert lateral >= u.track_half_width - st.SDF_RANGE[1] - 0.5


def test_starts_are_reproducible_from_the_track_seed(env, starts):
    assert st.off_nominal_starts(env, SEED, 12) == starts
    other = st.off_nominal_starts(env, SEED + 1, 12)
    assert [s["pose"] for s in other] != [s["pose"] for s in starts]


def test_the_config_spreads_the_starts_over_the_seeds_and_keeps_the_kinds_balanced():
    cfg = ss.StartStatesConfig(starts=7, track_seeds=3)
    assert cfg.seeds() == [(SEED, 3), (SEED + 1, 2), (SEED + 2, 2)] and cfg.assist.method == "copilot_only"
    assert ss.StartStatesConfig(starts=2, track_seeds=20).seeds() == [(SEED, 1), (SEED + 1, 1)]
    kinds = Counter(s["kind"] for s in ss.all_starts(cfg))
    assert sum(kinds.values()) == 7 and max(kinds.values()) - min(kinds.values()) <= 1
    for bad in ({"starts": 0}, {"steps": 1.5}, {"seed": -1}, {"workers": True}):
        with pytest.raises(ValueError, match=f"{next(iter(bad))} must be an integer"):
            ss.StartStatesConfig(**bad)


def test_speeds_say_drive_off_its_time_and_stalls():
    slow = ss.speed_outcome([2.0] * 29 + [10.0])  # 10 units/s at the 30th step: 3.0 s, just in time
    assert slow["drive_off"] and slow["drive_off_s"] == 3.0 and not slow["stalled"]
    late = ss.speed_outcome([2.0] * 30 + [12.0])
    assert not late["drive_off"] and late["drive_off_s"] == 3.1 and late["max_speed"] == 12.0
    stop = ss.speed_outcome([0.0] * 5 + [12.0] + [0.5] * 10 + [3.0])  # stood still for 1 s after moving
    assert stop["drive_off"] and stop["stalled"] and stop["longest_stall_s"] == 1.0
    assert not ss.speed_outcome([0.0] * 20 + [4.0] + [0.5] * 9)["stalled"]  # 0.9 s; the first 2 s never moved


def test_one_start_drives_end_to_end_with_the_shipped_models(tmp_path):
    from dsafe_agents.controller import SharedAutonomyConfig

    models = SharedAutonomyConfig().models.load()
    cfg = ss.StartStatesConfig(starts=2, track_seeds=1, steps=3, workers=1)
    records = ss.run_start_states(cfg, models, SweepOptions.for_workers(1, progress=False))
    assert [(r["track_seed"], r["index"], r["kind"]) for r in records] == [(SEED, 0, "obstacle"), (SEED, 1, "edge")]
    for r in records:
        moved = np.linalg.norm(np.subtract(r["end_pose"][:2], r["pose"][:2]))  # began at the pose (Box2D: float32)
        assert r["steps"] == 3 and moved <= r["distance"] + 1e-4 and r["distance"] <= r["max_speed"] * 0.3 + 1e-4
        assert r["min_sdf"] <= r["sdf"] + 1e-4 and (r["min_sdf"] > 0 or r["failure_step"] in range(3))
        assert not r["drive_off"] or r["drive_off_s"] <= 0.3  # 3 steps: 0.3 s
        assert isinstance(r["reference_drive_off"], bool) and r["reference_failure_step"] in (None, 0, 1, 2)
    table = ss.write_start_states_report(tmp_path, records, cfg, 1.0)
    body = json.loads((tmp_path / "start_states.json").read_text())
    assert body["records"] == records and body["config"]["assist"]["method"] == "copilot_only"
    assert body["summary"]["all"]["starts"] == 2 and "| **all** | 2 |" in table and "| angled |" not in table
    witnessed = [r for r in records if r["reference_drive_off"] and r["reference_failure_step"] is None]
    assert body["summary"]["all"]["witnessed"] == len(witnessed) and "Drive off where the expert does" in table
    assert body["summary"]["all"]["drive_offs_witnessed"] == sum(r["drive_off"] for r in witnessed)
    assert (tmp_path / "start_states.md").read_text().endswith(table + "\n")
    assert not list(tmp_path.glob(".*.tmp"))
    assert math.isclose(sum(s["starts"] for k, s in body["summary"].items() if k != "all"), 2)


def test_a_start_is_witnessed_only_when_the_expert_drives_off_without_failing():
    records = [{"kind": "obstacle", "blocked": False, "drive_off": True, "drive_off_s": 1.0, "failure_step": None,
                "stalled": False, "reference_drive_off": True, "reference_failure_step": None},
               {"kind": "obstacle", "blocked": False, "drive_off": False, "drive_off_s": None, "failure_step": None,
                "stalled": True, "reference_drive_off": True, "reference_failure_step": 12},  # the expert crashed
               {"kind": "edge", "blocked": True, "drive_off": False, "drive_off_s": None, "failure_step": None,
                "stalled": False, "reference_drive_off": False, "reference_failure_step": None}]
    s = ss.summarise(records)
    assert (s["open"], s["drive_offs"], s["witnessed"], s["drive_offs_witnessed"]) == (2, 1, 1, 1)
    assert "| obstacle | 2 | 0/2 (0 %) | 1/2 (50 %) | 1/2 (50 %) | 1/1 (100 %) |" in ss.start_states_table(records)
