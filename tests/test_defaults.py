"""The shipped default models: they load, plan finitely, and still measure what the manifest recorded."""

import json

import gymnasium as gym
import numpy as np
import pytest
import torch

import dsafe_env  # noqa: F401
from dsafe_agents import SharedAutonomyConfig, SharedAutonomyWrapper
from dsafe_agents.evaluation.shipping import quick_check
from dsafe_agents.loading import load_default_models
from dsafe_agents.shipped import CONFIG_FILE, DEFAULTS_DIR, sha256


@pytest.fixture(scope="module")
def manifest():
    return json.loads((DEFAULTS_DIR / "manifest.json").read_text())


def test_shipped_files_match_the_manifest(manifest):
    for name, meta in manifest["files"].items():
        path = DEFAULTS_DIR / name
        assert path.stat().st_size == meta["bytes"] and sha256(path) == meta["sha256"], name
    assert manifest["total_bytes"] < 10_000_000  # a few MB keeps the repository light


def test_default_wrapper_plans_finite_actions():
    env = SharedAutonomyWrapper(gym.make("DSafeCarRacing-v0"))
    obs, info = env.reset(seed=123)
    for _ in range(6):
        obs, _, _, _, info = env.step(np.array([0.0, 0.5], np.float32))
        assert np.all(np.isfinite(info["executed_action"]))
    ev, cp, dyn = load_default_models()
    ctx = env.decision_context()
    plans = ev.sample(ctx["evaluator_window"], ctx["action_window"], n=4, generator=torch.Generator().manual_seed(0))
    assert plans.shape == (4, ev.config.t_pred, 2) and torch.isfinite(plans).all()


def test_quick_check_reproduces_the_manifest(manifest):
    torch.set_num_threads(1)
    now = quick_check(*load_default_models())
    for key, value in manifest["quick_check"].items():
        assert now[key] == pytest.approx(value, abs=0.05), key


def test_load_default_of_each_kind():
    from dsafe_agents.copilot import Copilot
    from dsafe_agents.evaluator import Evaluator
    from dsafe_agents.policy import DiffusionPolicy

    assert Evaluator.load_default().config.t_pred == 30 and Copilot.load_default().config.t_pred == 15
    with pytest.raises(ValueError, match="concrete kind"):
        DiffusionPolicy.load_default()


def test_ship_from_a_pipeline_run_folder(tmp_path, usage_error):
    from dsafe_agents.cli import main
    from dsafe_agents.copilot import Copilot, CopilotConfig
    from dsafe_agents.diffusion.unet import UNetConfig
    from dsafe_agents.evaluator import Evaluator, EvaluatorConfig
    from dsafe_agents.learned_surrogate import LearnedSurrogate
    from dsafe_agents.surrogate import BicycleModel
    from dsafe_agents.training.distill import make_student

    torch.manual_seed(0)
    unet = UNetConfig(channels=(8, 16), n_groups=4)
    run = tmp_path / "run"
    for d in ("evaluator", "copilot", "trigger"):
        (run / d).mkdir(parents=True)
    evaluator = Evaluator(EvaluatorConfig(t_obs=4, t_pred=30, use_vision=False, num_diffusion_steps=10, unet=unet))
    evaluator.save(run / "evaluator" / "evaluator.pt")
    Copilot(CopilotConfig(t_obs=4, t_pred=15, use_vision=False, num_diffusion_steps=3, unet=unet)).save(
        run / "copilot" / "copilot.pt")
    BicycleModel().save(run / "bicycle.json")
    LearnedSurrogate(8).save(run / "recovery_surrogate.pt")
    setting = {"kind": "recoverability", "auto": False, "recovery": {"lookahead": 3}}
    (run / "trigger" / "config.json").write_text(json.dumps({"trigger": setting}))  # what calibrate-trigger writes
    (run / "manifest.json").write_text(json.dumps({"command": "dsafe pipeline --out run", "seed": 0}))
    out = tmp_path / "defaults"
    teacher = ["--set", "models.evaluator=evaluator.pt"]
    assert main(["ship", "--run", str(run), "--out", str(out), *teacher]) == 0  # a run without a student
    assert set(json.loads((out / "manifest.json").read_text())["files"]) == {
        "evaluator.pt", "copilot.pt", "bicycle.json", "recovery_surrogate.pt", "config.json"}
    (run / "evaluator_student").mkdir()
    make_student(evaluator, 2).save(run / "evaluator_student" / "student.pt")
    assert main(["ship", "--run", str(run), "--out", str(out), "--set", "authority.rho_min=0.2",
                 "--set", "models.evaluator=evaluator_student.pt"]) == 0
    shipped = json.loads((out / "manifest.json").read_text())
    assert shipped["built_by"] == "dsafe pipeline --out run" and shipped["pipeline"]["seed"] == 0
    assert set(shipped["files"]) == {"evaluator.pt", "evaluator_student.pt", "copilot.pt", "bicycle.json",
                                     "recovery_surrogate.pt", "config.json"}
    assert shipped["evaluator_student_train_info"] == {} and Evaluator.load(
        out / "evaluator_student.pt").config.distilled_steps == 2
    config = json.loads((out / "config.json").read_text())
    trigger = config["trigger"]
    assert (trigger["kind"], trigger["auto"], trigger["recovery"]["lookahead"]) == ("recoverability", False, 3)
    assert config["authority"]["rho_min"] == 0.2
    assert SharedAutonomyConfig.from_dict(config).selection == SharedAutonomyConfig().selection  # the rest as shipped
    assert config["models"]["evaluator"] == "evaluator_student.pt"
    for name, meta in shipped["files"].items():
        assert sha256(out / name) == meta["sha256"]
    with pytest.raises(SystemExit):
        main(["ship", "--run", str(tmp_path / "nothing"), "--out", str(out)])
    (run / "evaluator_student" / "student.pt").rename(run / "elsewhere.pt")
    err = usage_error(["ship", "--run", str(run), "--out", str(tmp_path / "x")])  # the config names the student
    assert "models.evaluator='evaluator_student.pt' is not among the files shipped" in err
    assert "--set models.evaluator=evaluator.pt" in err and not (tmp_path / "x").exists()
    with pytest.raises(ValueError, match="models.copilot must be one of"):
        SharedAutonomyConfig().override({"models.copilot": "copilot_student.pt"})
    err = usage_error(["ship", "--run", str(run), "--out", str(tmp_path / "x"),
                       "--evaluator-student", str(run / "evaluator" / "evaluator.pt")])
    assert "evaluator.pt: is the evaluator's teacher, not a few-step student" in err
    (run / "recovery_surrogate.pt").unlink()  # the shipped trigger names its learned surrogate
    err = usage_error(["ship", "--run", str(run), "--out", str(tmp_path / "x"), *teacher])
    assert "trigger.recovery.surrogate='recovery_surrogate.pt' is not shipped here" in err


def test_every_config_default_is_read_from_the_shipped_file():
    shipped = json.loads(CONFIG_FILE.read_text())
    assert SharedAutonomyConfig().to_dict() == shipped  # every field, and nothing the file does not hold
    assert SharedAutonomyConfig.from_dict(shipped) == SharedAutonomyConfig()


def test_code_revision_names_the_commit_and_flags_uncommitted_package_code(tmp_path):
    import shutil
    import subprocess

    from dsafe_agents.evaluation.shipping import code_revision

    assert code_revision(tmp_path) == "unknown"  # not a checkout
    if shutil.which("git") is None:
        pytest.skip("git is not installed")
    git = ["git", "-c", "user.name=t", "-c", "user.email=t@example.com"]
    (tmp_path / "dsafe_agents").mkdir()
    (tmp_path / "dsafe_agents" / "a.py").write_text("x = 1\n")
    subprocess.run(git + ["init", "-q"], cwd=tmp_path, check=True)
    subprocess.run(git + ["add", "."], cwd=tmp_path, check=True)
    subprocess.run(git + ["commit", "-qm", "one"], cwd=tmp_path, check=True)
    head = subprocess.run(["git", "rev-parse", "HEAD"], cwd=tmp_path, capture_output=True, text=True).stdout.strip()
    assert code_revision(tmp_path) == head
    (tmp_path / "notes.txt").write_text("outside the packages: still clean\n")
    assert code_revision(tmp_path) == head
    (tmp_path / "dsafe_agents" / "defaults").mkdir()
    (tmp_path / "dsafe_agents" / "defaults" / "copilot.pt").write_text("weights")  # shipped output, not code
    assert code_revision(tmp_path) == head
    (tmp_path / "dsafe_agents" / "styled.py").write_text("y = 2\n")  # a new, uncommitted module
    assert code_revision(tmp_path) == head + "+dirty"


def test_every_field_of_the_shared_autonomy_tree_defaults_to_the_shipped_file():
    """No default of the tree is repeated in code: each leaf field's default is read from defaults/config.json by
    its own dotted name, and a section's default is the section built from the file."""
    import dataclasses
    import functools

    from dsafe_agents.controller import SharedAutonomyConfig
    from dsafe_agents.shipped import shipped

    def leaves(cls, prefix=""):
        for f in dataclasses.fields(cls):
            name = prefix + f.name
            if dataclasses.is_dataclass(f.type if isinstance(f.type, type) else None) or (
                    f.default_factory is not dataclasses.MISSING and isinstance(f.default_factory, type)):
                yield from leaves(f.default_factory, name + ".")
            else:
                yield name, f

    seen = list(leaves(SharedAutonomyConfig))
    assert len(seen) > 40
    for name, f in seen:
        factory = f.default_factory
        assert isinstance(factory, functools.partial) and factory.func is shipped, f"{name}: not a shipped field"
        assert factory.args == (name,), f"{name} reads the shipped value of {factory.args}"
