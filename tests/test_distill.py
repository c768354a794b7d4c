"""Few-step students: the schedule they share with the teacher, distillation that closes the gap, their own chain
in the controller, and ``dsafe train student``."""

import json
import os

os.environ.setdefault("SDL_VIDEODRIVER", "dummy")

import pytest
import torch

from dsafe_agents.copilot import Copilot, CopilotConfig
from dsafe_agents.diffusion import UNetConfig
from dsafe_agents.diffusion.sampler import DDIMSampler, DDPMSampler, ddim_jump, strided_steps
from dsafe_agents.policy import DiffusionPolicy, own_chain
from dsafe_agents.training import TrainConfig, WindowTensors, fit_stats, train_policy
from dsafe_agents.training.distill import (
    PATH_KEY,
    distillation_loss,
    make_student,
    student_gap,
    student_schedule,
    teacher_paths,
)

SMALL_UNET = UNetConfig(channels=(16, 32), n_groups=4, step_embed_dim=16)


def _windows(n=256, seed=0):
    g = torch.Generator().manual_seed(seed)
    state = torch.randn((n, 3, 5), generator=g)
    steer = torch.tanh(state[:, -1, 2:3]).expand(n, 6)
    fut = torch.stack([steer, 0.5 * torch.ones(n, 6)], -1) + 0.05 * torch.randn((n, 6, 2), generator=g)
    return WindowTensors.from_arrays(state=state, future_action=fut, episode=torch.arange(n) // 32)


@pytest.fixture(scope="module")
def tiny_store(tmp_path_factory):
    from conftest import centerline_store

    return centerline_store(tmp_path_factory.mktemp("store") / "tiny.zarr", episodes=3, max_steps=50)


@pytest.fixture(scope="module")
def teacher():
    torch.manual_seed(0)
    model = Copilot(CopilotConfig(t_obs=3, t_pred=6, use_vision=False, cond_dim=16, obs_hidden=32, unet=SMALL_UNET))
    data = _windows()
    fit_stats(model, data)
    train_policy(model, data, None, TrainConfig(steps=150, batch_size=64, lr=5e-3, warmup_steps=10, val_every=0,
                                                progress=False))
    return model


def test_a_student_steps_only_where_the_teacher_chain_does():
    assert student_schedule(50, 2, 10) == [50, 25, 0]
    assert student_schedule(50, 5, 10) == strided_steps(50, 5)
    with pytest.raises(ValueError, match=r"3-step student's steps \[50, 33, 17, 0\] must be steps of the 10-step"):
        student_schedule(50, 3, 10)
    with pytest.raises(ValueError, match="must be steps of"):
        student_schedule(50, 10, 5)


def test_a_ddim_jump_takes_a_step_per_sample():
    sched = Copilot(CopilotConfig(t_obs=3, t_pred=6, use_vision=False, unet=SMALL_UNET)).schedule
    x, eps = torch.randn(2, 6, 2), torch.randn(2, 6, 2)
    both, _ = ddim_jump(x, eps, torch.tensor([50, 25]), torch.tensor([25, 0]), sched, clip=True)
    first, _ = ddim_jump(x[:1], eps[:1], 50, 25, sched, clip=True)
    second, x0 = ddim_jump(x[1:], eps[1:], 25, 0, sched, clip=True)
    assert torch.allclose(both, torch.cat([first, second]), atol=1e-6)
    assert torch.allclose(second, x0)  # the last jump lands on the clamped Tweedie estimate (ᾱ_0 = 1)
    assert x0.abs().max() <= 1.0


def test_teacher_paths_are_the_teacher_chain_at_the_student_steps(teacher):
    data = _windows(n=8, seed=3)
    paths = teacher_paths(teacher, data, student_steps=2, teacher_steps=10, draws=2, seed=5)
    assert len(paths) == 16 and paths.tensors[PATH_KEY].shape == (16, 3, 6, 2)
    assert torch.equal(paths.tensors["state"][8:], data.tensors["state"])  # the windows again, for a second draw
    start = paths.tensors[PATH_KEY][:8, 0]
    cond = teacher.encode_condition(data.batch(slice(None)))
    end = teacher.denoise(cond, start, None, sampler=DDIMSampler(10))
    assert torch.allclose(paths.tensors[PATH_KEY][:8, -1], end, atol=1e-5)  # from the same noise, the same plan
    assert not torch.allclose(paths.tensors[PATH_KEY][:8, 0], paths.tensors[PATH_KEY][8:, 0])  # a new draw


def test_distillation_brings_the_students_chain_to_the_teachers(teacher, tmp_path):
    student = make_student(teacher, 2)
    assert student.config.distilled_steps == 2 and isinstance(student.sampler, DDIMSampler)
    assert student.sampler.steps == 2 and own_chain(student) is student.sampler and own_chain(teacher) is None
    assert isinstance(teacher.sampler, DDPMSampler)
    data = _windows(seed=1)
    before = student_gap(student, teacher, data, teacher_steps=10)
    assert before["student"] > before["teacher_2_steps"]  # the teacher's ε read as a plan: a poor start
    paths = teacher_paths(teacher, data, student_steps=2, teacher_steps=10, draws=2, seed=0)
    train_policy(student, paths, None, TrainConfig(steps=600, batch_size=64, lr=3e-3, warmup_steps=10,
                                                   val_every=0, progress=False),
                 fit_normalization=False, loss=distillation_loss)
    after = student_gap(student, teacher, _windows(seed=2), teacher_steps=10)  # held-out windows
    assert after["student"] < 0.8 * after["teacher_2_steps"], (before, after)
    student.save(tmp_path / "student.pt")
    loaded = DiffusionPolicy.load(tmp_path / "student.pt")
    assert loaded.config.distilled_steps == 2 and loaded.sampler.steps == 2


def test_distillation_loss_refuses_paths_of_another_student(teacher):
    paths = teacher_paths(teacher, _windows(n=4), student_steps=5, teacher_steps=10, draws=1, seed=0)
    with pytest.raises(ValueError, match="holds 6 plans per window, a 2-step student needs 3"):
        distillation_loss(make_student(teacher, 2), paths.batch(slice(None)),
                          torch.Generator())


def test_the_controller_samples_a_student_with_its_own_chain(teacher):
    from dsafe_agents.controller import SharedAutonomyConfig, SharedAutonomyController
    from dsafe_agents.evaluator import Evaluator, EvaluatorConfig
    from dsafe_agents.surrogate import BicycleModel

    evaluator = Evaluator(EvaluatorConfig(t_obs=3, t_pred=6, use_vision=False, cond_dim=16, obs_hidden=32,
                                          unet=SMALL_UNET))
    cfg = SharedAutonomyConfig().override({"runtime.backend": "eager"})
    student = make_student(evaluator, 2)
    ctrl = SharedAutonomyController(student, teacher, BicycleModel.default(), config=cfg)
    assert ctrl.samplers["evaluator"].steps == 2 and ctrl.samplers["copilot"] is ctrl.sampler
    assert ctrl.sampler == cfg.sampler.build()


def test_train_student_command(tiny_store, tmp_path, capsys, usage_error):
    from dsafe_agents.cli import main

    out, cache = tmp_path / "runs", str(tmp_path / "cache")
    common = ["--val-fraction", "0.34", "--no-progress", "--latent-cache", cache]
    assert main(["train", "copilot", "--data", str(tiny_store), "--out", str(out / "cop"), "--no-vision",
                 "--channels", "16", "32", "--t-obs", "4", "--t-pred", "6", "--train-steps", "10", *common]) == 0
    teacher = str(out / "cop" / "copilot.pt")
    capsys.readouterr()
    assert main(["train", "student", "--teacher", teacher, "--data", str(tiny_store), "--out", str(out / "stu"),
                 "--train-steps", "6", "--val-every", "3", "--draws", "2", *common]) == 0
    assert "mean action distance from the teacher's plans: student" in capsys.readouterr().out
    student = DiffusionPolicy.load(out / "stu" / "student.pt")
    assert student.KIND == "copilot" and student.config.distilled_steps == 2
    info = json.loads((out / "stu" / "metrics.json").read_text())
    assert info["teacher_steps"] == 10 and info["draws"] == 2 and info["gap"]["student"] > 0
    assert len(info["val_loss"]) == 2 and (out / "stu" / "loss.png").stat().st_size > 0
    err = usage_error(["train", "student", "--teacher", teacher, "--data", str(tiny_store), "--out",
                       str(out / "x"), "--student-steps", "3", *common])
    assert "3-step student's steps" in err and not (out / "x").exists()
    err = usage_error(["train", "student", "--teacher", str(out / "stu" / "student.pt"), "--data", str(tiny_store),
                       "--out", str(out / "x"), *common])
    assert "is already a 2-step student" in err


def test_an_interrupted_student_resumes_to_the_weights_of_an_uninterrupted_run(tiny_store, tmp_path, sigint_at_update,
                                                                               capsys):
    from dsafe_agents.cli import main

    common = ["--val-fraction", "0.34", "--no-progress", "--latent-cache", str(tmp_path / "cache")]
    assert main(["train", "copilot", "--data", str(tiny_store), "--out", str(tmp_path / "cop"), "--no-vision",
                 "--channels", "16", "32", "--t-obs", "4", "--t-pred", "6", "--train-steps", "4", *common]) == 0
    args = ["train", "student", "--teacher", str(tmp_path / "cop" / "copilot.pt"), "--data", str(tiny_store),
            "--train-steps", "8", "--batch-size", "16", "--val-every", "4", "--checkpoint-every", "2", *common]
    assert main([*args, "--out", str(tmp_path / "whole")]) == 0
    sigint_at_update(5)  # Ctrl-C inside step 5
    assert main([*args, "--out", str(tmp_path / "cut")]) == 130
    assert "SIGINT after step 5 of 8" in capsys.readouterr().err
    sigint_at_update(None)
    assert main([*args, "--resume", "--out", str(tmp_path / "cut")]) == 0
    whole, cut = (DiffusionPolicy.load(tmp_path / d / "student.pt") for d in ("whole", "cut"))
    assert all(torch.equal(a, b) for a, b in zip(whole.state_dict().values(), cut.state_dict().values(), strict=True))
    assert json.loads((tmp_path / "cut" / "metrics.json").read_text())["resumed_at"] == [5]
