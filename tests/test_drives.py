"""The drives benchmark: every assisted drive against the same driver alone on the same seed."""

import json

import pytest

from dsafe_agents.evaluation.drives import DrivesConfig, drive, drives_table, join_runs, run_drives, summarise
from dsafe_agents.evaluation.sweeps import SweepOptions


def run_record(failure=None, takeovers=(), copilot=0, steps=100, progress=0.5, driver="human:novice", seed=1,
               assisted=True):
    return {"driver": driver, "seed": seed, "assisted": assisted, "steps": steps, "failure_step": failure,
            "progress": progress, "lap_complete": False, "mean_speed": 20.0, "takeovers": list(takeovers),
            "copilot_steps": copilot, "wall_s": 1.0}


def test_joined_runs_say_prevented_introduced_false_takeover_and_lead():
    prevented = join_runs(run_record(failure=50, assisted=False), run_record(takeovers=[44], copilot=10))
    assert prevented["prevented"] and not prevented["introduced"] and prevented["lead_time_s"] == pytest.approx(0.6)
    late = join_runs(run_record(failure=50, assisted=False), run_record(failure=52, takeovers=[51]))
    assert not late["prevented"] and late["lead_time_s"] is None  # the takeover came after the failure alone
    false = join_runs(run_record(assisted=False), run_record(takeovers=[10], copilot=20))
    assert false["false_takeover"] and false["copilot_share"] == pytest.approx(0.2) and not false["introduced"]
    introduced = join_runs(run_record(assisted=False), run_record(failure=70, takeovers=[60]))
    assert introduced["introduced"] and introduced["false_takeover"]
    quiet = join_runs(run_record(assisted=False, progress=0.5), run_record(progress=0.45))
    s = summarise([prevented, late, false, introduced, quiet])
    assert (s["needed"], s["prevented"], s["fine"], s["false_takeovers"], s["introduced"]) == (2, 1, 3, 2, 1)
    assert s["announced_in_time"] == 1 and s["progress_ratio_fine"] == pytest.approx((1 + 1 + 0.9) / 3)
    table = drives_table([prevented, false])
    assert "| **all** | 2 | 1 | 1/1 (100 %) |" in table and "1/1 (100 %)" in table


def test_until_its_first_takeover_an_assisted_drive_is_the_drive_alone(tiny_models):
    from dsafe_agents.controller import SharedAutonomyConfig

    ev, cp = tiny_models(ev_t_pred=12, cp_t_pred=8)
    from dsafe_agents.surrogate import BicycleModel

    cfg = DrivesConfig(drivers=("human:distracted",), episodes=1, max_steps=60, workers=1,
                       assist=SharedAutonomyConfig().override({"method": "human_only", "sampler.steps": 2}))
    alone, shadow = drive("human:distracted", 7, cfg), drive("human:distracted", 7, cfg, (ev, cp, BicycleModel()))
    assert (alone["failure_step"], alone["progress"], alone["steps"]) == (shadow["failure_step"], shadow["progress"],
                                                                        shadow["steps"])  # human_only changes nothing
    assert shadow["copilot_steps"] == 0


def test_run_drives_joins_both_runs_of_every_drive(tiny_models, tmp_path):
    from dsafe_agents.controller import SharedAutonomyConfig
    from dsafe_agents.evaluation.drives import write_drives_report
    from dsafe_agents.surrogate import BicycleModel

    ev, cp = tiny_models(ev_t_pred=12, cp_t_pred=8)
    cfg = DrivesConfig(drivers=("expert", "human:aggressive"), episodes=1, max_steps=40, workers=1,
                       assist=SharedAutonomyConfig().override({"sampler.steps": 2}))
    records = run_drives(cfg, (ev, cp, BicycleModel()), SweepOptions.for_workers(1, progress=False))
    assert [(r["driver"], r["seed"]) for r in records] == [("expert", 100_000), ("human:aggressive", 100_000)]
    table = write_drives_report(tmp_path, records, cfg, 1.0)
    assert json.loads((tmp_path / "drives.json").read_text()) == records and "| expert | 1 |" in table
    assert "Steering jumps > 0.5 outside emergencies (all)" in table
    assert all(0 <= r["steer_jumps_emergency"] <= r["steer_jumps"] for r in records)
    with pytest.raises(ValueError, match="unknown driver"):
        DrivesConfig(drivers=("nobody",))


def test_stalls_hand_backs_and_re_takes_are_counted_from_the_steps():
    import numpy as np

    from dsafe_agents.evaluation.drives import after_takeover

    speeds = np.array([20.0] * 5 + [0.5] * 12 + [10.0] * 5 + [0.2] * 5 + [20.0] * 10)
    held = np.array([False] * 3 + [True] * 22 + [False] * 3 + [True] * 2 + [False] * 7)
    out = after_takeover(speeds, held, takeovers=[3, 28])
    assert out["stalls"] == 1 and out["stall_steps"] == 12  # 1.2 s stopped while held; the 0.3 s stop is no stall
    assert out["stall_starts"] == [5]
    assert out["handbacks"] == [25, 30] and out["retakes"] == 1  # taken again 0.3 s after the first hand-back
    unheld = after_takeover(np.zeros(20), np.zeros(20, dtype=bool), takeovers=[])
    assert unheld == {"stalls": 0, "stall_steps": 0, "stall_starts": [], "handbacks": [], "retakes": 0}  # alone: none


def test_steering_jumps_count_the_copilots_and_excuse_emergency_holds():
    import numpy as np

    from dsafe_agents.evaluation.drives import steering_jumps

    steer = np.zeros(60)
    steer[2] = 0.9  # the driver's own jump, the copilot not holding the car: not counted
    steer[6:9] = [-0.8, 0.0, 0.4]  # two jumps (0 → -0.8 → 0) in a hold from step 5; 0 → 0.4 is within 0.5
    steer[46:49] = [0.7, 0.0, -0.3]  # two jumps in a hold from step 45
    held = np.zeros(60, dtype=bool)
    held[5:10] = True
    held[45:48] = True
    # an alert was up just before the first takeover; none in the 3 s before the second: its hold is excused
    out = steering_jumps(steer, held, takeovers=[5, 45], alerts=[[0, 4]])
    assert out == {"steer_jumps": 4, "steer_jumps_emergency": 2}
    assert steering_jumps(steer, held, [5, 45], [])["steer_jumps_emergency"] == 4  # both emergencies
    assert steering_jumps(steer, np.zeros(60, dtype=bool), [], []) == {"steer_jumps": 0, "steer_jumps_emergency": 0}
    ramp = np.array([0.1, np.float32(0.1) + np.float32(0.5), 1.0], np.float32).astype(float)  # reads 0.50000002
    assert steering_jumps(ramp, np.ones(3, dtype=bool), [0], [[0, 0]])["steer_jumps"] == 0


def test_drives_that_needed_help_are_held_to_the_experts_progress():
    from dsafe_agents.evaluation.drives import after_takeover_table

    ref = run_record(driver="expert", assisted=False, progress=0.8)
    helped = run_record(takeovers=[20], copilot=30, progress=0.6)
    helped.update(stalls=1, stall_steps=15, avoidable_stalls=1, handbacks=[50, 80], retakes=1)
    rec = join_runs(run_record(failure=40, assisted=False, progress=0.3), helped, reference=ref)
    assert rec["progress_reference"] == 0.8 and (rec["stalls"], rec["handbacks"], rec["retakes"]) == (1, 2, 1)
    s = summarise([rec])
    assert s["progress_needed_vs_reference"] == pytest.approx(0.75) and s["copilot_share_needed"] == pytest.approx(0.3)
    assert (s["stalled_drives"], s["stall_s"], s["takeovers_per_taken_drive"]) == (1, pytest.approx(1.5), 1.0)
    table = after_takeover_table([rec])
    assert "| **all** | 1 | 75 % | 30.0 % | 1/1 (100 %) | 1.5 | 1/1 (100 %) | 1.0 | 2 | 1/2 (50 %) |" in table


def test_failure_onset_is_the_last_lapse_or_swerve_in_the_window_before_a_failure_alone():
    from dsafe_agents.evaluation.drives import ONSET_WINDOW, failure_onset
    from dsafe_env.kinematics import CONTROL_PERIOD

    window = round(ONSET_WINDOW / CONTROL_PERIOD)
    events = [(0, "late obstacle 2"), (10, "swerve left"), (70, "lapse 12 steps"), (82, "swerve right")]
    assert failure_onset(90, events) == 82  # the last event before the failure
    assert failure_onset(75, events) == 70  # the swerve at 82 came after this failure
    assert failure_onset(10 + window, events[:2]) == 10 and failure_onset(11 + window, events[:2]) is None
    assert failure_onset(5, events) is None  # a late obstacle is no onset in time
    alone = run_record(failure=90, assisted=False)
    alone["onset_step"] = failure_onset(90, events)
    timed = join_runs(alone, run_record(takeovers=[85]))
    assert timed["onset_before_failure_s"] == pytest.approx(0.8) and timed["lead_time_s"] == pytest.approx(0.5)
    no_event = join_runs(run_record(failure=60, assisted=False), run_record(takeovers=[40]))
    fine = join_runs(run_record(assisted=False), run_record())
    assert no_event["onset_before_failure_s"] is None and fine["onset_before_failure_s"] is None
    s = summarise([timed, no_event, fine])
    assert (s["failures_with_onset"], s["onset_median_s"]) == (1, pytest.approx(0.8))
    assert "| 1.2 | 0.8 (1/2) | 100 % |" in drives_table([timed, no_event, fine])  # the lead median, then the onset
    assert "| 2.0 | – (0/1) |" in drives_table([no_event])  # a failure alone without a lapse or swerve


def test_a_drive_alone_records_the_onset_from_the_drivers_events():
    from dsafe_agents.evaluation.drives import ONSET_WINDOW
    from dsafe_env.kinematics import CONTROL_PERIOD

    cfg = DrivesConfig(drivers=("human:distracted", "expert"), episodes=1, max_steps=80, workers=1)
    records = [drive("human:distracted", seed, cfg) for seed in (100_000, 100_001, 100_002)]
    assert all(r["failure_step"] is not None for r in records)  # the distracted driver leaves these roads alone
    for r in records:  # each failure follows a lapse or swerve of the driver within the window
        assert 0 <= (r["failure_step"] - r["onset_step"]) * CONTROL_PERIOD <= ONSET_WINDOW
    expert = drive("expert", 100_000, cfg)
    assert expert["failure_step"] is None and expert["onset_step"] is None


def test_the_expert_witnesses_a_way_off_an_open_standstill_but_not_one_facing_a_block():
    import gymnasium as gym
    import numpy as np

    import dsafe_env  # noqa: F401
    from dsafe_agents.evaluation.drive_off import witness

    env = gym.make("DSafeCarRacing-v0")
    env.reset(seed=3)
    u = env.unwrapped
    k = 10  # a point of the centreline, facing along the road
    open_pose = [*u.track_centerline[k], u.track_headings[k]]
    ob = u.obstacles[0]
    facing = [*(ob.center - (ob.length / 2 + 1.0) * np.array([np.cos(ob.heading), np.sin(ob.heading)])), ob.heading]
    env.close()
    clear = witness("expert", 3, open_pose)
    assert clear["drive_off"] and clear["failure_step"] is None and clear["witnessed"]
    blocked = witness("expert", 3, facing)  # a unit behind the block's middle, facing it: no way round, no reverse
    assert not blocked["witnessed"]
