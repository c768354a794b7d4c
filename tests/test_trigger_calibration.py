"""Trigger calibration: closed-loop trade-off curves and the operating point."""

import json

import pytest

from dsafe_agents.evaluation.trigger_calibration import (
    PAPER,
    RECOVERABILITY,
    CalibrationConfig,
    choose,
    point,
    replace_values,
)


def rec(needed, prevented=False, takeover=None, lead=None):
    return {"needed": needed, "prevented": prevented, "false_takeover": (not needed) and takeover is not None,
            "lead_time_s": lead}


def test_a_point_counts_false_takeovers_on_fine_drives_and_prevented_failures_on_the_others():
    records = [rec(False), rec(False, takeover=3), rec(True, prevented=True, takeover=10, lead=0.7),
               rec(True, prevented=False, takeover=12, lead=0.2), rec(True)]
    p = point(records)
    assert (p["fine"], p["false_takeovers"], p["needed"], p["prevented"]) == (2, 1, 3, 1)
    assert p["false_takeover_rate"] == 0.5 and p["prevented_rate"] == pytest.approx(1 / 3)
    assert p["announced_in_time"] == 1 and p["lead_median_s"] == pytest.approx(0.45)


def test_the_operating_point_prevents_the_most_within_the_budget():
    rows = [{"curve": "r", "value": v, "false_takeover_rate": ft, "prevented_rate": pr, "lead_median_s": lead}
            for v, ft, pr, lead in ((0, 0.0, 0.6, 0.1), (1, 0.02, 0.9, 0.2), (2, 0.04, 0.9, 0.3),
                                    (3, 0.2, 1.0, 0.5))]
    assert choose(rows, "r", 0.05)["value"] == 1  # 0.9 prevented within 5 %; ties go to fewer false takeovers
    assert choose(rows, "r", 0.5)["value"] == 3
    assert choose([{**r, "false_takeover_rate": 0.5 + r["false_takeover_rate"]} for r in rows], "r", 0.05)[
        "value"] == 0  # nothing within the budget: the fewest false takeovers


def test_config_names_a_bad_curve_value_before_anything_runs():
    with pytest.raises(ValueError, match="trigger.recovery.lookahead"):
        CalibrationConfig(curves=(replace_values(RECOVERABILITY, (2, -1)),))
    with pytest.raises(ValueError, match="trigger.risk.threshold"):
        CalibrationConfig(curves=(replace_values(PAPER, (1.5,)),))
    with pytest.raises(ValueError, match="false_takeover_budget"):
        CalibrationConfig(false_takeover_budget=2.0)
    with pytest.raises(ValueError, match="episodes"):
        CalibrationConfig(episodes=0)


def test_calibrate_trigger_command_writes_the_curves_the_choice_and_a_config_to_ship(tmp_path, capsys, tiny_models):
    from dsafe_agents.cli import main

    ev, cp = tmp_path / "ev.pt", tmp_path / "cp.pt"
    for model, path in zip(tiny_models(ev_t_pred=12, cp_t_pred=8), (ev, cp), strict=True):
        model.save(path)
    out = tmp_path / "cal"
    argv = ["calibrate-trigger", "--out", str(out), "--evaluator", str(ev), "--copilot", str(cp), "--drivers",
            "expert,human:distracted", "--episodes", "1", "--max-steps", "30", "--lookaheads", "0,2",
            "--thresholds", "0.9", "--workers", "1", "--no-progress", "--set", "sampler.steps=2"]
    assert main(argv) == 0
    doc = json.loads((out / "trigger.json").read_text())
    assert [(r["curve"], r["value"]) for r in doc["rows"]] == [("recoverability", 0), ("recoverability", 2),
                                                               ("paper", 0.9)]
    assert all(r["fine"] + r["needed"] == 2 for r in doc["rows"])
    assert doc["chosen"]["curve"] == "recoverability" and doc["chosen"]["value"] in (0, 2)
    shipped = json.loads((out / "config.json").read_text())["trigger"]
    assert shipped["kind"] == "recoverability" and shipped["recovery"]["lookahead"] == doc["chosen"]["value"]
    assert (out / "trigger_tradeoff.png").stat().st_size > 0 and "chosen: recoverability" in capsys.readouterr().out
    with pytest.raises(SystemExit):
        main([*argv, "--lookaheads", "-1"])
