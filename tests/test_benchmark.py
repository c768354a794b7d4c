"""dsafe benchmark end to end on tiny untrained models: records, Table III, trigger analysis, figures."""

import json

from dsafe_agents.cli import main
from dsafe_agents.evaluation.sweeps import SweepOptions


def test_benchmark_command_writes_tables_records_and_figures(tmp_path, capsys, tiny_models):
    ev, cp = tmp_path / "ev.pt", tmp_path / "cp.pt"
    for model, path in zip(tiny_models(), (ev, cp), strict=True):
        model.save(path)
    out = tmp_path / "bench"
    rc = main(["benchmark", "--episodes", "1", "--handover-drivers", "human:aggressive", "--methods",
               "diffusion_safe,simple_blend", "--drivers", "expert,human:aggressive", "--max-steps", "40",
               "--evaluator", str(ev), "--copilot", str(cp), "--workers", "1", "--handover-max-steps", "120",
               "--out", str(out), "--sweep-triggers", "1", "--rho-min-values", "0.3"])
    assert rc == 0
    text = capsys.readouterr().out
    assert "Table III" in text and "| diffusion_safe |" in text and "| **all** | 2 |" in text
    # the resolved configuration of each part it ran, named at the end
    assert f"the resolved configuration of each part: {out / 'drives_config.json'}, {out / 'config.json'}" in text
    assert json.loads((out / "config.json").read_text())["max_steps"] == 120
    assert json.loads((out / "drives_config.json").read_text())["max_steps"] == 40
    assert len(json.loads((out / "drives.json").read_text())) == 2
    records = json.loads((out / "records.json").read_text())
    assert {r["method"] for r in records} == {"diffusion_safe", "simple_blend"}
    for r in records:
        assert r["seed"] == 100_000 and r["human"] == "aggressive"
        if r["triggered"]:
            assert r["window_steps"] >= 7 and r["failure"] in (None, "off_road", "collision")
            assert (r["failure"] is None) == r["success"]
            # the certificate check's record over the window: simple_blend's copilot always plans at rho = 1
            assert r["max_plan_rho"] is not None and 0.3 <= r["max_plan_rho"] <= 1.0
            assert r["max_plan_rho"] == 1.0 or r["method"] == "diffusion_safe"
            assert isinstance(r["min_plan_certificate"], float)
            # the paper's window as written ends at the first rho = 1: never longer than the benchmark's
            assert 1 <= r["paper_window_steps"] <= r["window_steps"]
            assert r["paper_window_jerk"] >= 0 and r["paper_window_fidelity"] <= 0
    for name in ("table_iii.md", "trigger.md", "paper_window.md", "records.csv", "config.json"):
        assert (out / name).stat().st_size > 0
    if any(r["triggered"] for r in records if r["method"] == "diffusion_safe"):
        assert (out / "rho_sweep.png").exists() and (out / "unsafe_vs_rho.png").exists()


def test_config_file_and_set_flags_set_the_assist_config(tmp_path):
    import argparse

    import pytest

    from dsafe_agents.commands._common import resolve_config
    from dsafe_agents.commands.benchmark import add_arguments

    parser = argparse.ArgumentParser()
    add_arguments(parser)
    calibrated = tmp_path / "config.json"  # what `dsafe calibrate-trigger` writes
    calibrated.write_text(json.dumps({"trigger": {"kind": "risk", "risk": {"horizon": 10, "threshold": 0.7}},
                                      "margin": {"risk": 0.5}}))
    argv = ["--config", str(calibrated), "--set", "trigger.risk.threshold=0.6"]
    cfg = resolve_config(parser.parse_args(argv), "benchmark")
    t = cfg.trigger
    assert (t.kind, t.risk.horizon, t.risk.threshold, cfg.margin.risk) == ("risk", 10, 0.6, 0.5)
    cfg = resolve_config(parser.parse_args(["--set", "selection.candidates=4", "--set", "selection.escalate=false",
                                            "--set", "trigger.risk.horizon=null"]), "benchmark")
    assert (cfg.selection.candidates, cfg.selection.escalate, cfg.trigger.risk.horizon) == (4, False, None)
    (tmp_path / "bad.json").write_text('{"trigger": {"eta": 1}}')
    for argv in (["--config", str(tmp_path / "bad.json")], ["--set", "selection.candidates=0"],
                 ["--set", "selection.candidates=0"], ["--set", "t_exec=0"], ["--set", "nothing"]):
        with pytest.raises(SystemExit) as e:  # named, before any model is loaded or file written
            main(["benchmark", *argv, "--out", str(tmp_path / "never")])
        assert e.value.code == 2
    assert not (tmp_path / "never").exists()


def test_forced_handover_comes_the_lead_before_the_unassisted_failure(tmp_path, tiny_models):
    from dsafe_agents.controller import SharedAutonomyConfig
    from dsafe_agents.evaluation.benchmark import BenchmarkConfig, run_benchmark
    from dsafe_agents.surrogate import BicycleModel

    ev, cp = tiny_models()
    cfg = BenchmarkConfig(episodes=2, humans=("aggressive",), methods=("diffusion_safe", "hard_switch"),
                          max_steps=150, workers=1, forced_lead=1.0,
                          assist=SharedAutonomyConfig().override({"trigger.risk.threshold": 0.01, "sampler.steps": 2}))
    res = run_benchmark(cfg, (ev, cp, BicycleModel()), SweepOptions.for_workers(1, progress=False))
    failing = {k: v for k, v in res["failures"].items() if v is not None and v >= 10}
    assert failing, "the aggressive human should fail within 15 s on one of the two seeds"
    for r in res["records"]:
        f = r["unassisted_failure_step"]
        assert f is not None and f >= 10  # episodes whose human stays safe are not handed over
        # a near-zero eta would fire at once; with the trigger off the handover waits for the forced step
        t_exec = cfg.assist.t_exec
        assert r["triggered"] and r["trigger_step"] == (f - 10) // t_exec * t_exec
    assert len(res["records"]) == 2 * len(failing)


def test_paired_difference_pairs_handovers_by_human_and_seed():
    import pytest

    from dsafe_agents.evaluation.benchmark import paired_difference, table_iii

    def rec(method, seed, jerk, triggered=True):
        return {"method": method, "human": "novice", "seed": seed, "triggered": triggered, "jerk": jerk,
                "fidelity": -jerk, "success": True, "failure": None}

    records = [rec("a", 1, 0.1), rec("a", 2, 0.3), rec("a", 3, 0.5), rec("b", 2, 0.2), rec("b", 1, 0.1),
               rec("b", 3, 9.0, triggered=False)]  # seed 3 has no pair: b never took over there
    d = paired_difference(records, "a", "b", "jerk")
    assert d["n"] == 2 and d["lower"] == 0 and d["higher"] == 1  # seed 1 ties, seed 2: 0.3 - 0.2
    assert d["mean"] == pytest.approx(0.05) and d["sem"] == pytest.approx(0.05 / 2 ** 0.5)
    with pytest.raises(ValueError, match="share no triggered handover"):
        paired_difference(records, "a", "c", "jerk")
    assert "0.300 ± 0.16" in table_iii(records, ("a",), decimals=3)
    assert "0.30 ± 0.16" in table_iii(records, ("a",))


def test_an_interrupted_benchmark_resumes_without_repeating_finished_episodes(tmp_path, tiny_models, monkeypatch):
    import pytest

    import dsafe_agents.evaluation.drives as drives_module

    ev, cp = tmp_path / "ev.pt", tmp_path / "cp.pt"
    for model, path in zip(tiny_models(), (ev, cp), strict=True):
        model.save(path)
    argv = ["benchmark", "--episodes", "2", "--drivers", "expert,human:novice", "--max-steps", "30",
            "--handover-drivers", "", "--evaluator", str(ev), "--copilot", str(cp), "--workers", "1",
            "--out", str(tmp_path / "b"), "--no-progress", "--set", "sampler.steps=2"]
    real, calls = drives_module.drive, []

    def run_of(args):
        return args[0], args[1], args[3] is not None  # driver, seed, assisted

    def interrupted(*args, **kw):
        if len(calls) == 3:
            raise KeyboardInterrupt
        calls.append(run_of(args))
        return real(*args, **kw)

    monkeypatch.setattr(drives_module, "drive", interrupted)
    assert main(argv) == 130  # interrupted after three of the eight runs
    kept = list((tmp_path / "b" / "jobs" / "drives" / "jobs").glob("*.npz"))
    assert len(kept) == 3
    counted = []
    monkeypatch.setattr(drives_module, "drive", lambda *a, **k: counted.append(run_of(a)) or real(*a, **k))
    assert main(argv) == 0
    assert len(counted) == 5 and not set(counted) & set(calls)  # only the five runs not kept run again
    assert len(json.loads((tmp_path / "b" / "drives.json").read_text())) == 4
    with pytest.raises(SystemExit):
        main([*argv[:-2], "--set", "sampler.steps=3"])  # another sweep in the same folder is refused by name
