"""Diffusion-native handover by partial diffusion (paper Sec. II-E, Eq. 13, Algorithm 1).

A human-intent plan is forward-noised to step ``k_ρ = round(ρ K)`` with the
closed form (Eq. 13) and the *guided* copilot reverse chain is run from
``k_ρ`` down to 0 (Algorithm 1). ``ρ = 0`` returns the human plan unchanged
(no noise, no model call); ``ρ = 1`` starts from pure Gaussian noise, which is
the full safety-guided copilot (Eq. 6). The chain is noised *to* ``k_ρ`` and
denoised *from* ``k_ρ``: the first reverse step is ``k_ρ → k_ρ - 1``.

Horizons: the evaluator's human plan (``t_pred = 30``) is longer than the
copilot's (``15``). Partial diffusion uses the human plan's **first** copilot
``t_pred`` actions, the part that will be executed next; a human plan shorter
than the copilot horizon is padded by repeating its last action.

The ``copilot`` argument is anything with ``schedule``, ``config.t_pred``,
``encode_condition(obs_window)``, ``denoise(cond, x_start, k_start, generator,
guidance)`` (the reverse chain of Eq. 7 / 12 from ``x^{k_start}`` to ``x^0``),
``normalize_actions`` and ``unnormalize_actions``: the diffusion copilot of
:mod:`dsafe_agents.copilot`.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import torch

from dsafe_agents.diffusion.sampling import q_sample
from dsafe_agents.diffusion.strided import strided_sample_loop
from dsafe_agents.guidance import GuidanceConfig, SafetyGuidance
from dsafe_agents.risk import horizon_certificate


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
    human_plan: torch.Tensor | None = None,
    guidance: SafetyGuidance | None = None,
    generator: torch.Generator | None = None,
    n: int = 1,
    num_steps: int | None = None,
    noise: torch.Tensor | None = None,
) -> torch.Tensor:
    """Algorithm 1: noise ``human_plan`` to ``k_ρ`` (Eq. 13) and run the (guided) reverse chain to 0.

    Returns ``(n, t_pred, 2)`` plans in real action units. ``human_plan`` is
    ``(T, 2)`` or ``(n, T, 2)``; it may be omitted only for ``ρ = 1``.
    ``condition`` is the copilot's encoded observation window (computed once).
    ``num_steps`` (the faster path) runs the chain from ``k_ρ`` in that many
    strided DDIM updates instead of ``k_ρ`` DDPM steps. ``noise`` ``(n, t_pred, 2)``: the Gaussian draw of
    Eq. 13 (or the starting noise at ρ = 1), default drawn from ``generator``.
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
    shape = (n, t_pred, 2)
    if noise is None:
        noise = torch.randn(shape, generator=generator)
    elif tuple(noise.shape) != shape:
        raise ValueError(f"noise must have shape {shape}, got {tuple(noise.shape)}")
    if k_rho == sched.K:
        x = noise  # Alg. 1 line 5: full copilot from pure noise
    else:
        x0 = copilot.normalize_actions(human_plan)
        x = q_sample(x0, k_rho, noise, sched)  # Eq. 13 / Alg. 1 line 3
    if num_steps is None:
        x = copilot.denoise(condition, x, k_rho, generator, guidance)  # Alg. 1 lines 6-13
    else:
        clip = bool(getattr(copilot.config, "clip_sample", False))
        x = strided_sample_loop(copilot.eps_fn(condition), x, k_rho, sched, num_steps, generator, guidance, clip=clip)
        if clip:
            x = x.clamp(-1, 1)
    return copilot.unnormalize_actions(x)


def guided_plan(
    copilot: Any,
    obs_window: Any,
    state: Any,
    certificate: Any,
    dynamics: Any,
    rho: float = 1.0,
    human_plan: torch.Tensor | None = None,
    config: GuidanceConfig | None = None,
    prev_action: Any = None,
    generator: torch.Generator | None = None,
    n: int = 1,
    num_steps: int | None = None,
) -> tuple[torch.Tensor, SafetyGuidance]:
    """The safety-guided copilot plan ``p^guide(· | O_t; ρ)`` (Eq. 6, Alg. 1), and its guidance record.

    Encodes the observation window once, builds :class:`SafetyGuidance` for
    the current state, and runs :func:`partial_diffusion`. ``config.scale = 0``
    is the unguided copilot.
    """
    cond, guidance = _condition_and_guidance(copilot, obs_window, state, certificate, dynamics, config, prev_action)
    plan = partial_diffusion(copilot, cond, rho, human_plan, guidance, generator, n, num_steps)
    return plan, guidance


def _condition_and_guidance(
    copilot: Any, obs_window: Any, state: Any, certificate: Any, dynamics: Any, config: GuidanceConfig | None,
    prev_action: Any, continue_from: Any = None,
) -> tuple[Any, SafetyGuidance]:
    """The copilot's encoded observation window (once per replan) and the guidance for the current state."""
    cond = copilot.encode_condition(obs_window)
    guidance = SafetyGuidance(
        certificate, dynamics, state, copilot.unnormalize_actions, copilot.schedule.K, config, prev_action,
        continue_from,
    )
    return cond, guidance


@dataclass
class CertifiedPlan:
    """The plan :func:`certified_plan` keeps, with the ρ it was denoised from and its horizon certificate."""

    plan: torch.Tensor  # (t_pred, 2) real actions
    rho: float  # the ρ the kept plan was partially diffused from (>= the requested ρ; 0 for the human fallback)
    certificate: float  # Eq. 3: the lowest V its surrogate rollout reaches
    safe: bool  # certificate > margin
    levels_tried: int  # levels sampled before one had a safe candidate (or all; the emergency level counts)


MAX_LEVELS = 4  # what certified_plan may sample: the three ρ levels of escalation and the emergency level


def escalation_levels(rho: float, escalate: bool) -> list[float]:
    """The ρ levels :func:`certified_plan` tries in turn: ``ρ``, then halfway to 1, then 1 (with ``escalate``)."""
    rho = float(rho)
    if not escalate or rho >= 1.0:
        return [rho]
    return [rho, 0.5 * (rho + 1.0), 1.0]


def certified_plan(
    copilot: Any,
    obs_window: Any,
    state: Any,
    certificate: Any,
    dynamics: Any,
    rho: float,
    human_plan: torch.Tensor | None,
    config: GuidanceConfig | None = None,
    prev_action: Any = None,
    generator: torch.Generator | None = None,
    candidates: int = 8,
    num_steps: int | None = None,
    escalate: bool = True,
    margin: float = 0.0,
    reference: torch.Tensor | None = None,
    continuity: float = 0.0,
    decay: float = 1.0,
    fallback: torch.Tensor | None = None,
    noise: torch.Tensor | None = None,
) -> CertifiedPlan:
    """Guided partial diffusion whose plan is checked by the horizon certificate (beyond the paper).

    At each ρ level of :func:`escalation_levels`, ``candidates`` guided plans are drawn by
    :func:`partial_diffusion` (Alg. 1) and scored by Eq. 3 through ``F_hat``. The first level with a plan
    whose certificate exceeds ``margin`` wins; among its safe plans the one closest (mean action distance)
    to the human plan is kept when ρ < 1 (the least intervention that is safe), else the one closest to
    ``reference`` (e.g. the rest of the plan being executed, for continuity), else the safest. With
    ``continuity > 0`` and a ``prev_action``, the choice among safe plans adds ``continuity`` times the
    distance from a plan's first action to ``prev_action`` (the step Eq. 15 scores), so that a replan at
    every step does not jump between equally good samples. ``decay`` in (0, 1] weights step ``k`` of the
    distance to the reference by ``decay ** k`` (1: the mean over the plan), so the actions executed before
    the next replan count most. When no level has a safe plan, the safest plan of all is kept; a
    ``fallback`` plan (the human-intent plan itself, ρ = 0) is scored too and kept, with ``rho = 0``, when
    it is safer than every candidate: a copilot that cannot find a safe plan does not override a human
    whose own plan the certificate rates safer (e.g. one braking for an obstacle). With
    ``config.smoothness > 0`` the smoothness term continues from ``prev_action`` when ``continuity > 0``,
    and an emergency level (the last ρ level again, smoothness off) is tried after the others before the
    safest plan is kept: a smooth plan must never be the reason the car cannot brake. ``candidates = 1`` with
    ``escalate = False`` is :func:`guided_plan` with ``n = 1`` (same random draws). ``noise``
    ``(levels, candidates, t_pred, 2)``: the starting noise of each level (default: drawn from ``generator``).
    """
    if isinstance(candidates, bool) or int(candidates) != candidates or candidates < 1:
        raise ValueError(f"candidates must be an integer >= 1, got {candidates!r}")
    if not continuity >= 0:
        raise ValueError(f"continuity must be >= 0, got {continuity!r}")
    if not 0 < decay <= 1:
        raise ValueError(f"decay must be in (0, 1], got {decay!r}")
    t_pred = int(copilot.config.t_pred)
    cond, guidance = _condition_and_guidance(copilot, obs_window, state, certificate, dynamics, config, prev_action,
                                             prev_action if continuity > 0 else None)
    levels = [(level, False) for level in escalation_levels(rho, escalate)]
    if guidance.config.smoothness > 0:  # an emergency level: smoothness must never keep the car from braking
        levels.append((levels[-1][0], True))
    if noise is not None and noise.shape[0] < len(levels):
        raise ValueError(f"noise holds {noise.shape[0]} levels, {len(levels)} may be sampled (MAX_LEVELS)")
    best: tuple[float, torch.Tensor, float] | None = None  # (certificate, plan, ρ) of the safest plan so far
    for i, (level, emergency) in enumerate(levels, start=1):
        guide = guidance.unsmoothed() if emergency else guidance
        human = human_plan if level < 1.0 else None
        eps = None if noise is None else noise[i - 1]
        plans = partial_diffusion(copilot, cond, level, human, guide, generator, int(candidates), num_steps, eps)
        plans = plans.detach()
        finite = torch.isfinite(plans).flatten(1).all(dim=1)
        if not bool(finite.any()):
            raise FloatingPointError("copilot returned a non-finite plan")
        with torch.no_grad():  # a non-finite candidate is never kept
            r = horizon_certificate(certificate, dynamics, state, torch.where(finite[:, None, None], plans, 0.0),
                                    prev_action)
        r = torch.where(finite, r, torch.full_like(r, -torch.inf))
        safe = r > margin
        if bool(safe.any()):
            cost = _choice_cost(plans, human if human is not None else reference, prev_action, continuity, t_pred,
                                decay)
            if cost is None:
                idx = int(torch.argmax(torch.where(safe, r, torch.full_like(r, -torch.inf))))
            else:
                idx = int(torch.argmin(torch.where(safe, cost, torch.full_like(cost, torch.inf))))
            return CertifiedPlan(plans[idx], level, float(r[idx]), True, i)
        idx = int(torch.argmax(r))
        if best is None or float(r[idx]) > best[0]:
            best = (float(r[idx]), plans[idx], level)
    if fallback is not None:
        fb = fit_horizon(torch.as_tensor(fallback, dtype=torch.float32), t_pred)
        if bool(torch.isfinite(fb).all()):
            with torch.no_grad():
                r_fb = float(horizon_certificate(certificate, dynamics, state, fb[None], prev_action)[0])
            if r_fb > best[0]:
                return CertifiedPlan(fb, 0.0, r_fb, r_fb > margin, len(levels))
    return CertifiedPlan(best[1], best[2], best[0], False, len(levels))


def _choice_cost(
    plans: torch.Tensor, reference: torch.Tensor | None, prev_action: Any, continuity: float, t_pred: int,
    decay: float = 1.0,
) -> torch.Tensor | None:
    """Cost of each candidate ``(n,)`` for :func:`certified_plan`'s choice; ``None``: nothing to compare with."""
    cost = None
    if reference is not None:
        ref = fit_horizon(torch.as_tensor(reference, dtype=torch.float32), t_pred)
        w = decay ** torch.arange(t_pred, dtype=plans.dtype)
        cost = ((plans - ref).norm(dim=-1) * (w / w.sum())).sum(dim=-1)
    if continuity > 0 and prev_action is not None:
        jump = (plans[:, 0] - torch.as_tensor(prev_action, dtype=torch.float32).reshape(1, 2)).norm(dim=-1)
        cost = continuity * jump if cost is None else cost + continuity * jump
    return cost
