"""Diffusion-native handover by partial diffusion (paper Sec. II-E, Eq. 13, Algorithm 1).

A human-intent plan is forward-noised to step ``k_ρ = round(ρ K)`` with the closed form (Eq. 13) and
the *guided* copilot reverse chain is run from ``k_ρ`` down to 0 (Algorithm 1). ``ρ = 0`` returns the
human plan unchanged (no noise, no model call); ``ρ = 1`` starts from pure Gaussian noise, which is the
full safety-guided copilot (Eq. 6). The chain is noised *to* ``k_ρ`` and denoised *from* ``k_ρ``: the
first reverse step is ``k_ρ → k_ρ - 1`` (or the sampler's first stride from ``k_ρ``).

Horizons: the evaluator's human plan (``t_pred = 30``) is longer than the copilot's (``15``). Partial
diffusion uses the human plan's **first** copilot ``t_pred`` actions, the part that will be executed
next; a human plan shorter than the copilot horizon is padded by repeating its last action.

The ``copilot`` argument is anything with ``schedule``, ``config.t_pred``, ``encode_condition``,
``denoise(cond, x_start, k_start, generator, guidance, sampler=...)``, ``normalize_actions`` and
``unnormalize_actions``: the diffusion copilot of :mod:`dsafe_agents.copilot`.
"""

from __future__ import annotations

from typing import Any

import torch

from dsafe_agents.diffusion.process import q_sample
from dsafe_agents.diffusion.sampler import Sampler
from dsafe_agents.guidance import Guidance, PaceTerm


def diffusion_step_of_ratio(rho: float, num_steps: int) -> int:
    """``k_ρ = round(ρ K)`` for the forward-diffusion ratio ``ρ ∈ [0, 1]`` (Sec. II-E)."""
    if not 0.0 <= float(rho) <= 1.0:
        raise ValueError(f"forward-diffusion ratio rho must be in [0, 1], got {rho!r}")
    return int(round(float(rho) * num_steps))


def fit_horizon(plan: torch.Tensor, t_pred: int) -> torch.Tensor:
    """The first ``t_pred`` actions of ``plan`` ``(..., T, 2)``, padded with its last action if shorter."""
    if plan.shape[-2] >= t_pred:
        return plan[..., :t_pred, :]
    pad = plan[..., -1:, :].expand(*plan.shape[:-2], t_pred - plan.shape[-2], plan.shape[-1])
    return torch.cat([plan, pad], dim=-2)


def partial_diffusion(
    copilot: Any,
    condition: Any,
    rho: float,
    *,
    human_plan: torch.Tensor | None = None,
    guidance: Guidance | None = None,
    generator: torch.Generator | None = None,
    n: int = 1,
    sampler: Sampler | None = None,
) -> torch.Tensor:
    """Algorithm 1: noise ``human_plan`` to ``k_ρ`` (Eq. 13) and run the (guided) reverse chain to 0.

    Returns ``(n, t_pred, 2)`` plans in real action units. ``human_plan`` is ``(T, 2)`` or ``(n, T, 2)``;
    it may be omitted only for ``ρ = 1``. ``condition`` is the copilot's encoded observation window
    (computed once). ``sampler`` is the reverse chain (default: the copilot's own).
    """
    sched = copilot.schedule
    k_rho = diffusion_step_of_ratio(rho, sched.K)
    t_pred = int(copilot.config.t_pred)
    if human_plan is None and k_rho < sched.K:
        raise ValueError(f"partial diffusion with rho={rho} (k_rho={k_rho} < K={sched.K}) needs a human plan")
    if human_plan is not None:
        human_plan = torch.as_tensor(human_plan, dtype=torch.float32)
        if human_plan.ndim == 2:
            human_plan = human_plan.unsqueeze(0)
        if human_plan.ndim != 3 or human_plan.shape[-1] != 2:
            raise ValueError(f"human_plan must have shape (T, 2) or (n, T, 2), got {tuple(human_plan.shape)}")
        if not torch.isfinite(human_plan).all():
            raise ValueError("human_plan contains NaN or infinite actions")
        human_plan = fit_horizon(human_plan, t_pred).expand(n, t_pred, 2)
    if k_rho == 0:
        return human_plan.clone()  # ρ = 0: the human plan itself, no noise, no model call
    noise = torch.randn((n, t_pred, 2), generator=generator)
    if k_rho == sched.K:
        x = noise  # Alg. 1 line 5: full copilot from pure noise
    else:
        x = q_sample(copilot.normalize_actions(human_plan), k_rho, noise, sched)  # Eq. 13 / Alg. 1 line 3
    x = copilot.denoise(condition, x, k_rho, generator, guidance, sampler=sampler)  # Alg. 1 lines 6-13
    return copilot.unnormalize_actions(x)


def guided_plan(
    copilot: Any,
    condition: Any,
    guidance: Guidance | None,
    rho: float = 1.0,
    *,
    human_plan: torch.Tensor | None = None,
    generator: torch.Generator | None = None,
    n: int = 1,
    sampler: Sampler | None = None,
) -> torch.Tensor:
    """``n`` draws of the safety-guided copilot plan ``p^guide(· | O_t; ρ)`` (Eq. 6, Alg. 1), ``(n, t_pred, 2)``.

    :func:`partial_diffusion` of ``human_plan`` at ``ρ`` under ``guidance`` (built for this replan by
    :func:`~dsafe_agents.guidance.make_guidance`; None or ``GuidanceConfig.off()``'s: the copilot's prior alone).
    Below ``ρ = 1`` the guidance's pace term is dropped: the pace is the copilot's own, and a human plan being handed
    over is not sped up. :func:`~dsafe_agents.controller.selection.certified_plan`, the copilot's plan, draws its
    candidates here.
    """
    if guidance is not None and rho < 1.0:
        guidance = guidance.without(PaceTerm)
    return partial_diffusion(copilot, condition, rho, human_plan=human_plan if rho < 1.0 else None,
                             guidance=guidance, generator=generator, n=n, sampler=sampler)
