"""``dsafe pipeline --budget quick`` end to end: every stage, the manifest, and a resumed run that redoes nothing.

The one slow test of the suite (minutes): it is the CI smoke test of the command that rebuilds the
shipped models.
"""

import json

import pytest

from dsafe_agents.cli import main

pytestmark = pytest.mark.slow

STAGES = ["collect D_copilot", "collect D_copilot recoveries", "collect D_eval", "train encoder", "fit dynamics",
          "fit recovery surrogate", "train copilot",
          "train evaluator", "distil evaluator student", "eval evaluator", "eval copilot", "calibrate trigger",
          "drives benchmark", "handover benchmark", "handover benchmark, forced lead"]


def test_quick_pipeline_builds_every_stage_and_resumes(tmp_path, capsys):
    out = tmp_path / "run"
    assert main(["pipeline", "--out", str(out), "--budget", "quick", "--workers", "2"]) == 0
    manifest = json.loads((out / "manifest.json").read_text())
    assert list(manifest["stages"]) == STAGES
    assert manifest["command"].startswith("dsafe pipeline --out") and "--budget quick" in manifest["command"]
    assert manifest["data"]["copilot"]["episodes"] == 6 + 2  # the demonstrations and the recoveries
    assert manifest["data"]["eval"]["episodes"] == 8
    assert set(manifest["metrics"]) == {"evaluator", "copilot", "trigger", "drives", "table_iii",
                                        "table_iii_forced_lead"}
    chosen = manifest["metrics"]["trigger"]["chosen"]
    assert chosen["parameter"] == "trigger.recovery.lookahead" and chosen["value"] == 2
    calibrated = json.loads((out / "trigger" / "config.json").read_text())
    assert calibrated["trigger"]["kind"] == "recoverability" and calibrated["trigger"]["recovery"]["lookahead"] == 2
    assert calibrated["trigger"]["recovery"]["surrogate"] == str(out / "recovery_surrogate.pt")  # the run's own
    assert "| **all** | 12 |" in manifest["metrics"]["drives"]  # twelve drivers, one seed each
    assert manifest["stages"]["train encoder"]["argv"][:2] == ["train", "encoder"]  # each stage's command line
    assert "| diffusion_safe |" in manifest["metrics"]["table_iii"]
    assert manifest["stages"]["distil evaluator student"]["argv"][:2] == ["train", "student"]
    # the evaluator ends on its best validation weights, the copilot on its last
    assert "--keep-best" in manifest["stages"]["train evaluator"]["argv"]
    assert "--keep-best" not in manifest["stages"]["train copilot"]["argv"]
    assert json.loads((out / "evaluator" / "metrics.json").read_text())["best_step"] > 0
    assert manifest["stages"]["drives benchmark"]["argv"][manifest["stages"]["drives benchmark"]["argv"].index(
        "--evaluator") + 1].endswith("evaluator_student/student.pt")  # the benchmarks run the shipped choice
    for path in ("encoder/encoder.pt", "copilot/copilot.pt", "evaluator/evaluator.pt", "bicycle.json",
                 "recovery_surrogate.pt",
                 "evaluator_student/student.pt",
                 "trigger/trigger.json", "trigger/trigger_tradeoff.png", "drives/drives.json",
                 "handover/records.json", "handover_forced/records.json"):
        assert (out / path).stat().st_size > 0, path
    # the forced-lead table hands over only episodes whose unassisted human fails
    for r in json.loads((out / "handover_forced" / "records.json").read_text()):
        assert r["unassisted_failure_step"] is not None and r["triggered"]
    capsys.readouterr()
    assert main(["pipeline", "--out", str(out), "--budget", "quick", "--workers", "2"]) == 0
    text = capsys.readouterr().out
    assert text.count("output exists, skipped") == len(STAGES)
