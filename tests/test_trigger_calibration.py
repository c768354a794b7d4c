"""Calibration of the risk trigger: replaying settings on recorded validation drives."""

import numpy as np
import pytest

from dsafe_agents.evaluation.trigger_calibration import (
    CalibrationConfig,
    classify,
    grid_search,
    risk_trace,
    score_setting,
)
from dsafe_agents.trigger import RiskTrigger, TriggerConfig


def drive(name, failure, steps, unsafe, n=10, held=None):
    """A recorded drive whose unsafe fraction per (replan, horizon) is ``unsafe``: certificates -1 or +5."""
    k = np.rint(np.asarray(unsafe) * n).astype(int)  # (R, H) unsafe samples
    minv = np.where(np.arange(n)[None, :, None] < k[:, None, :], -1.0, 5.0).astype(np.float32)
    held = np.full(k.shape, 5.0, np.float32) if held is None else np.asarray(held, np.float32)
    return {"driver": name, "seed": 0, "failure": failure, "steps": steps, "minv": minv, "held": held}


def test_classify_by_lead_time():
    assert classify(None, None, 0.3, 3.0) == "quiet"
    assert classify(10, None, 0.3, 3.0) == "alarm"
    assert classify(None, 50, 0.3, 3.0) == "missed"
    assert classify(60, 50, 0.3, 3.0) == "missed"  # after the failure
    assert classify(49, 50, 0.3, 3.0) == "late"  # 0.1 s ahead
    assert classify(40, 50, 0.3, 3.0) == "timely"  # 1 s ahead
    assert classify(10, 50, 0.3, 3.0) == "early"  # 4 s ahead


def _drives():
    steps = np.arange(0, 100, 2)
    # a safe drive with one risky spike at step 20 on the short horizon, and risk everywhere on the long one
    safe = np.zeros((50, 2), dtype=np.float32)
    safe[10, 0] = 0.8
    safe[:, 1] = 0.9
    # a drive that fails at step 80: the short horizon sees it from step 66 on
    fail = np.zeros((50, 2), dtype=np.float32)
    fail[33:, 0] = 0.8
    fail[:, 1] = 0.9
    return [drive("a", None, steps, safe), drive("b", 80, steps, fail)]


def test_scores_and_grid_prefer_the_setting_that_separates_failures_from_safe_drives():
    cfg = CalibrationConfig(horizons=(10, 30), thresholds=(0.5,), consecutive=(1, 2), warmups=(0,), margins=(0.0,),
                            inaction=(False,))
    base = dict(threshold=0.5, warmup=0, margin=0.0, inaction=False)
    one = score_setting(_drives(), 0, cfg.trigger(horizon=10, consecutive=1, **base), cfg)
    assert (one["timely"], one["alarm"], one["J"]) == (1, 1, 0.0)  # the spike is a false alarm
    two = score_setting(_drives(), 0, cfg.trigger(horizon=10, consecutive=2, **base), cfg)
    assert (two["timely"], two["alarm"], two["J"]) == (1, 0, 1.0)
    assert two["lead_mean_s"] == pytest.approx(1.2)  # trigger at 68, failure at 80
    long = score_setting(_drives(), 1, cfg.trigger(horizon=30, consecutive=1, **base), cfg)
    assert (long["early"], long["alarm"], long["J"]) == (1, 1, -1.0)
    best = grid_search(_drives(), cfg)[0]
    assert (best["horizon"], best["consecutive"], best["J"]) == (10, 2, 1.0)


def test_config_validation_names_the_bad_value():
    with pytest.raises(ValueError, match="thresholds"):
        CalibrationConfig(thresholds=(0.5, 1.2))
    with pytest.raises(ValueError, match="min_lead"):
        CalibrationConfig(min_lead=3.0, max_lead=1.0)
    with pytest.raises(ValueError, match="episodes"):
        CalibrationConfig(episodes=0)


def test_calibrate_trigger_command_writes_the_setting_and_reuses_its_drives(tmp_path, capsys, tiny_models):
    import json

    from dsafe_agents.cli import main

    ev = tmp_path / "ev.pt"
    tiny_models()[0].save(ev)
    out = tmp_path / "cal"
    argv = ["calibrate-trigger", "--out", str(out), "--evaluator", str(ev), "--drivers", "expert,human:aggressive",
            "--episodes", "1", "--max-steps", "40", "--horizons", "4,12", "--thresholds", "0.5", "--workers", "1",
            "--no-progress", "--set", "sampler.steps=2"]
    assert main(argv) == 0
    doc = json.loads((out / "trigger.json").read_text())
    assert set(doc["setting"]) == {"horizon", "threshold", "consecutive", "warmup", "margin", "inaction"}
    assert doc["setting"]["horizon"] in (4, 12) and len(doc["drives"]) == 2
    assert json.loads((out / "config.json").read_text()) == {"trigger": doc["setting"]}  # for --config and ship
    assert (out / "grid.csv").read_text().count("\n") == 1 + 2 * 1 * 3 * 3 * 2 * 2  # x 2 margins x inaction
    assert (out / "trigger_calibration.png").stat().st_size > 0
    capsys.readouterr()
    assert main(argv + ["--thresholds", "0.5,0.7"]) == 0  # a new grid replays the same drives
    assert "reusing the 2 drives" in capsys.readouterr().out
    for bad in (["--horizons", "0"], ["--set", "t_exec=0"]):
        with pytest.raises(SystemExit):
            main(argv + bad)


def test_the_timely_objective_ranks_detection_before_quiet():
    steps = np.arange(0, 100, 2)
    noisy = np.zeros((50, 2), dtype=np.float32)
    noisy[5:, 0] = 0.8  # the short horizon alarms on every safe drive, the long one never does
    fail = np.zeros((50, 2), dtype=np.float32)
    fail[33:, 0] = 0.8  # only the short horizon announces the failure at step 80, 1.4 s ahead
    drives = [{**drive("a", None, steps, noisy), "seed": s} for s in (0, 1)]
    drives.append(drive("b", 80, steps, fail))
    kw = dict(horizons=(5, 30), thresholds=(0.5,), consecutive=(1,), warmups=(0,), margins=(0.0,), inaction=(False,))
    timely = grid_search(drives, CalibrationConfig(objective="timely", **kw))[0]
    youden = grid_search(drives, CalibrationConfig(objective="youden", **kw))[0]
    assert (timely["horizon"], timely["timely"], timely["alarm"]) == (5, 1, 2)
    assert (youden["horizon"], youden["timely"], youden["alarm"]) == (30, 0, 0)
    with pytest.raises(ValueError, match="objective"):
        CalibrationConfig(objective="f1")


def test_the_in_time_objective_counts_an_early_trigger_as_a_detection():
    steps = np.arange(0, 100, 2)
    early = np.zeros((50, 2), dtype=np.float32)
    early[5:, 1] = 0.8  # the long horizon fires at step 10, 7 s before the failure at step 80
    early[38:, 0] = 0.8  # the short one at step 76, 0.4 s before it
    late = np.zeros((50, 2), dtype=np.float32)
    late[20:, 1] = 0.8  # the long horizon 5 s before the failure at step 90
    late[45:, 0] = 0.8  # the short one too late: 0 s before it
    drives = [drive("a", 80, steps, early), drive("b", 90, steps, late)]
    kw = dict(horizons=(5, 30), thresholds=(0.5,), consecutive=(1,), warmups=(0,), margins=(0.0,), inaction=(False,))
    in_time = grid_search(drives, CalibrationConfig(**kw))[0]  # the default objective
    timely = grid_search(drives, CalibrationConfig(objective="timely", **kw))[0]
    assert (in_time["horizon"], in_time["early"], in_time["late"]) == (30, 2, 0)
    assert (timely["horizon"], timely["timely"], timely["late"]) == (5, 1, 1)


def test_margin_and_inaction_raise_the_risk_before_the_boundary():
    steps = np.arange(0, 20, 2)
    d = drive("a", None, steps, np.zeros((10, 1)))
    d["minv"][6:, :3, 0] = 1.0  # from step 12 three samples pass within 1 unit of the boundary
    d["held"][4:, 0] = 0.5  # from step 8 the held command comes within 0.5 units
    def trace(margin, inaction):
        return risk_trace(d, 0, RiskTrigger(TriggerConfig.paper(margin=margin, inaction=inaction)))

    np.testing.assert_allclose(trace(0.0, False), 0.0)
    np.testing.assert_allclose(trace(1.5, False), [0] * 6 + [0.3] * 4, rtol=1e-6)
    np.testing.assert_allclose(trace(0.0, True), 0.0)  # the held command stays inside
    np.testing.assert_allclose(trace(1.0, True), [0] * 4 + [1.0] * 6)
    with pytest.raises(ValueError, match="margins"):
        CalibrationConfig(margins=(-1.0,))
    with pytest.raises(ValueError, match="inaction"):
        CalibrationConfig(inaction=())
