"""Few-step students of a diffusion policy: a chain of a few DDIM jumps that lands where the teacher's chain does.

A student has its teacher's architecture, normalisation and visual encoder, and starts from its weights
(:func:`make_student`). Its chain is ``S`` strided DDIM jumps ``K = k_0 > k_1 > ... > k_S = 0``
(:func:`~dsafe_agents.diffusion.sampler.strided_steps`), each of them a step of the teacher's
``teacher_steps``-step DDIM chain, so that the teacher's deterministic chain (η = 0) passes through every
``k_i``. For each training window and noise draw ξ the teacher's chain is run once and its plans at the
student's steps are kept (:func:`teacher_paths`). The student is then trained by the policies' loop (AdamW,
EMA, validation, resume) so that one jump from the teacher's ``x^{k_i}`` lands on the teacher's ``x^{k_{i+1}}``
(:func:`distillation_loss`): progressive distillation (Salimans & Ho, 2022) with all of the teacher's steps
between two of the student's in one go, on the teacher's own path.

The student is an ordinary policy checkpoint whose config has ``distilled_steps = S``: its own sampler
(:attr:`~dsafe_agents.policy.DiffusionPolicy.sampler`) is that chain, and the shared-autonomy controller
samples it with that chain. :func:`student_gap` measures how far the student's plans land from the teacher's
for the same draws.
"""

from __future__ import annotations

import dataclasses
from typing import Any

import torch

from dsafe_agents.diffusion.sampler import DDIMSampler, ddim_jump, strided_steps
from dsafe_agents.policy import DiffusionPolicy
from dsafe_agents.training.data import WindowTensors

PATH_KEY = "teacher_path"  # the window tensors' key of the teacher's plans at the student's steps


def student_schedule(num_steps: int, student_steps: int, teacher_steps: int) -> list[int]:
    """The student's steps ``[K, ..., 0]``; ValueError unless each is a step of the teacher's chain."""
    student = strided_steps(num_steps, student_steps)
    teacher = strided_steps(num_steps, teacher_steps)
    if len(student) > len(teacher) or not set(student) <= set(teacher):
        raise ValueError(f"a {student_steps}-step student's steps {student} must be steps of the "
                         f"{teacher_steps}-step teacher chain {teacher} (K = {num_steps})")
    return student


def make_student(teacher: DiffusionPolicy, student_steps: int) -> DiffusionPolicy:
    """A copy of ``teacher`` (weights, normalisation, embedded encoder) marked as a ``student_steps`` student.

    Its U-Net's output is read as the clean plan (``PolicyConfig.distilled_steps``), so the teacher's ε read so is
    a poor start that distillation undoes."""
    config = dataclasses.replace(teacher.config, distilled_steps=int(student_steps))
    student = type(teacher)(config, teacher.stats, teacher.encoder)
    student.obs_encoder.load_state_dict(teacher.obs_encoder.state_dict())
    student.unet.load_state_dict(teacher.unet.state_dict())
    return student


@torch.no_grad()
def teacher_paths(
    teacher: DiffusionPolicy, data: WindowTensors, *, student_steps: int, teacher_steps: int, draws: int,
    seed: int, batch_size: int = 1024, progress: bool = False,
) -> WindowTensors:
    """``data`` repeated ``draws`` times, each window with the teacher's plans ``(S + 1, t_pred, 2)`` (normalised)
    at the student's steps under :data:`PATH_KEY`, for one noise draw each (seeded with ``seed``)."""
    from tqdm import tqdm

    if isinstance(draws, bool) or not isinstance(draws, int) or draws < 1:
        raise ValueError(f"draws must be an integer >= 1, got {draws!r}")
    keep = student_schedule(teacher.schedule.K, student_steps, teacher_steps)
    sampler = DDIMSampler(teacher_steps)
    g = torch.Generator().manual_seed(seed)
    n = len(data)
    index = torch.arange(n).repeat(draws)
    paths = torch.empty(len(index), len(keep), int(teacher.config.t_pred), 2)
    teacher.eval()
    for start in tqdm(range(0, len(index), batch_size), desc="teacher paths", disable=not progress,
                      mininterval=1.0):
        rows = index[start : start + batch_size]
        cond = teacher.encode_condition(data.batch(rows))
        x = torch.randn(len(rows), int(teacher.config.t_pred), 2, generator=g)
        seen: dict[int, torch.Tensor] = {}

        def eps_fn(x_k: torch.Tensor, k: int, seen=seen, cond=cond) -> torch.Tensor:
            seen[k] = x_k
            return teacher.predict_noise(cond, x_k, k)

        seen[0] = sampler.run(eps_fn, x, teacher.schedule.K, teacher.schedule, clip=teacher.config.clip_sample)
        paths[start : start + len(rows)] = torch.stack([seen[k] for k in keep], dim=1)
    tensors = {k: v[index] for k, v in data.tensors.items()}
    return WindowTensors({**tensors, PATH_KEY: paths}, data.episode[index], data.t[index])


def distillation_loss(student: DiffusionPolicy, batch: dict[str, torch.Tensor],
                      generator: torch.Generator) -> torch.Tensor:
    """The error of one student jump ``x^{k_i} → x^{k_{i+1}}`` (the jump ``i`` drawn per window) from the teacher's
    ``x^{k_i}``, against the teacher's ``x^{k_{i+1}}`` (module docstring).

    The error is the squared distance, in normalised plan units, to where the jump lands, clamped as the sampler
    clamps it. The student predicts the plan (``PolicyConfig.distilled_steps``): with ε, the landing's slope in ε
    is several hundred at the first jump from ``K``.
    """
    path = batch[PATH_KEY]
    ks = torch.tensor(strided_steps(student.schedule.K, int(student.config.distilled_steps)), device=path.device)
    if path.shape[1] != len(ks):
        raise ValueError(f"{PATH_KEY} holds {path.shape[1]} plans per window, a {len(ks) - 1}-step student "
                         f"needs {len(ks)}")
    b = path.shape[0]
    jump = torch.randint(0, len(ks) - 1, (b,), generator=generator).to(path.device)
    rows = torch.arange(b, device=path.device)
    x_k, target = path[rows, jump], path[rows, jump + 1]
    k, k_next = ks[jump], ks[jump + 1]
    eps = student.predict_noise(student.encode_condition(batch), x_k, k)
    landed, _ = ddim_jump(x_k, eps, k, k_next, student.schedule, clip=student.config.clip_sample)
    return ((landed - target) ** 2).mean()


@torch.no_grad()
def student_gap(student: DiffusionPolicy, teacher: DiffusionPolicy, data: WindowTensors, *, teacher_steps: int,
                windows: int = 512, seed: int = 0) -> dict[str, float]:
    """How far the student's own chain lands from the teacher's for the same windows and noise draws: the mean
    per-action distance in real action units of the student, and of the teacher's ``student_steps``-step DDIM
    chain (what the student replaces), from the teacher's ``teacher_steps`` chain, on up to ``windows`` windows."""
    idx = torch.linspace(0, len(data) - 1, min(len(data), windows)).round().long().unique()
    batch = data.batch(idx)
    steps = int(student.config.distilled_steps)
    plans = {}
    for name, model, sampler in (("teacher", teacher, DDIMSampler(teacher_steps)), ("student", student, None),
                                 ("teacher_short", teacher, DDIMSampler(steps))):
        cond = model.encode_condition(batch)
        x = torch.randn(len(idx), int(model.config.t_pred), 2, generator=torch.Generator().manual_seed(seed))
        plans[name] = model.unnormalize_actions(model.denoise(cond, x, None, sampler=sampler))

    def gap(name: str) -> float:
        return float((plans[name] - plans["teacher"]).norm(dim=-1).mean())

    return {"student": gap("student"), f"teacher_{steps}_steps": gap("teacher_short"), "windows": len(idx)}


def describe(gap: dict[str, Any]) -> str:
    """One line of :func:`student_gap`'s figures."""
    others = ", ".join(f"{k.replace('_', ' ')} {v:.4f}" for k, v in gap.items() if k not in ("student", "windows"))
    return f"mean action distance from the teacher's plans: student {gap['student']:.4f}, {others} " \
           f"({gap['windows']} windows)"
