"""Recovery: whether a certified way out still exists after the human's next steps (beyond the paper).

In the manner of model-predictive shielding (Bastani et al. 2021; Banerjee et al. 2024), a state is
*recoverable* when some plan of a small family of recovery manoeuvres, rolled out from it through the
surrogate ``F_hat``, keeps the car at least ``margin`` world units inside the safe set for the whole
manoeuvre (Eq. 3 with a margin for ``F_hat``'s error). The manoeuvres are open-loop: a constant steering
command held with a braking or coasting longitudinal command (:func:`recovery_plans`).

:func:`steps_to_unrecoverable` asks it after the human's hypothesised next steps: holding the current
command for ``0, 1, .., L`` steps (the human keeps doing what they do, as in a lapse), then the best
recovery manoeuvre. The first number of held steps after which no manoeuvre is certified, or after which
the held steps themselves leave the safe set, is the time to the last safe moment to intervene. The
recoverability trigger (:mod:`dsafe_agents.trigger`) fires when it is within its lookahead, and the
certified plan selection (:mod:`~dsafe_agents.controller.selection`) falls back on the best manoeuvre
when no copilot plan passes, so that the recovery the trigger counted on is also the one executed.
"""

from __future__ import annotations

from typing import Any

import numpy as np
import torch

from dsafe_agents.risk import error_margin, speed_margin


def recovery_plans(horizon: int, steers: tuple[float, ...], longitudinals: tuple[float, ...]) -> torch.Tensor:
    """The manoeuvre family ``(len(steers) * len(longitudinals), horizon, 2)``: every pair held ``horizon`` steps."""
    pairs = torch.tensor([[s, v] for v in longitudinals for s in steers], dtype=torch.float32)
    return pairs[:, None, :].expand(-1, int(horizon), 2).contiguous()


def held_then_recover(actions: Any, recoveries: torch.Tensor, max_held: int) -> torch.Tensor:
    """Plans ``(R, max_held + 1, B, max_held + T, 2)``: each command of ``actions`` ``(R, 2)`` held ``l`` steps
    (index ``l``), then manoeuvre ``b``; the steps after the manoeuvre repeat its last action (not scored)."""
    a = torch.as_tensor(actions, dtype=torch.float32).reshape(-1, 1, 1, 1, 2)
    b, t, _ = recoveries.shape
    n = int(max_held)
    steps = torch.arange(n + t).reshape(1, 1, -1)
    held = torch.arange(n + 1).reshape(-1, 1, 1)
    idx = (steps - held).clamp(0, t - 1)  # (n + 1, 1, n + t): the manoeuvre step each plan step runs
    manoeuvre = recoveries[torch.arange(b).reshape(1, -1, 1), idx]  # (n + 1, B, n + t, 2)
    is_held = (steps < held).unsqueeze(-1)  # (n + 1, 1, n + t, 1)
    return torch.where(is_held, a, manoeuvre.unsqueeze(0))


def steps_to_unrecoverable(
    certificate: Any, dynamics: Any, states: Any, actions: Any, recoveries: torch.Tensor, *, max_held: int,
    margin: float, margin_per_unit: float | None = None, prev_actions: Any = None,
    margin_per_speed: float | None = None, margin_speed: float = 0.0, substeps: int = 1,
) -> np.ndarray:
    """For each of ``R`` situations, the fewest held steps of its command after which no recovery manoeuvre is
    certified; -1 where every number of held steps up to ``max_held`` leaves one.

    ``states`` ``(R, 5)``, ``actions`` and ``prev_actions`` ``(R, 2)`` (or a single situation without the R
    axis). 0 means the state is already unrecoverable. Held steps must keep ``V > 0``; a manoeuvre must keep
    ``V > margin`` over its whole horizon, a margin that grows with the path covered from the start when
    ``margin_per_unit`` is set (:func:`~dsafe_agents.risk.error_margin`), up to a cap that grows with the
    situation's speed above ``margin_speed`` when ``margin_per_speed`` is set
    (:func:`~dsafe_agents.risk.speed_margin`). ``substeps`` > 1 reads ``V`` at that many points along each step's
    path and keeps the lowest (:func:`path_values`). Returns an int array ``(R,)``.
    """
    states = torch.as_tensor(states, dtype=torch.float32).reshape(-1, 5)
    r = states.shape[0]
    plans = held_then_recover(actions, recoveries, max_held)  # (R, n, B, total, 2)
    _, n, b, total, _ = plans.shape
    prev = None if prev_actions is None else torch.as_tensor(prev_actions, dtype=torch.float32).reshape(r, 1, 1, 2)
    with torch.no_grad():
        pos = dynamics.rollout(states.reshape(r, 1, 1, 5), plans, prev)[..., :2]
        v = path_values(certificate, states[:, :2].reshape(r, 1, 1, 1, 2), pos, substeps)  # (R, n, B, total)
        cap = speed_margin(margin, states[:, 3:5].norm(dim=-1), margin_per_speed, margin_speed)
        m = error_margin(pos, states[:, :2].reshape(r, 1, 1, 2), cap.reshape(r, 1, 1, 1), margin_per_unit)
    t = recoveries.shape[1]
    steps = torch.arange(total)
    held = torch.arange(n)[:, None]
    in_held = (steps[None, :] < held)[None, :, None, :]
    in_recovery = ((steps[None, :] >= held) & (steps[None, :] < held + t))[None, :, None, :]
    held_safe = torch.where(in_held, v > 0, torch.ones_like(v, dtype=torch.bool)).all(-1)[..., 0]  # (R, n)
    recovery_safe = torch.where(in_recovery, v > m, torch.ones_like(v, dtype=torch.bool)).all(-1).any(-1)
    bad = ~(held_safe & recovery_safe)  # (R, n)
    first = torch.where(bad.any(-1), bad.float().argmax(-1), torch.full((r,), -1))
    return first.numpy().astype(np.int64)


def path_values(certificate: Any, start: torch.Tensor, positions: torch.Tensor, substeps: int) -> torch.Tensor:
    """The lowest ``V`` over each step's path ``(..., T)``: at ``substeps`` points evenly along the segment from the
    previous position (``start`` ``(..., 1, 2)`` before the first) to each of ``positions`` ``(..., T, 2)``, the last
    of them the position itself. The env checks collisions at 5 physics substeps per step, so at speed a path that
    clips an obstacle between two 10 Hz positions is a collision that ``V`` at the positions alone does not see."""
    if substeps == 1:
        return certificate.value_torch(positions)
    prev = torch.cat([start.expand(*positions.shape[:-2], 1, 2), positions[..., :-1, :]], dim=-2)
    frac = torch.arange(1, substeps + 1, dtype=positions.dtype) / substeps
    points = prev[..., None, :] + (positions - prev)[..., None, :] * frac[:, None]  # (..., T, S, 2)
    return certificate.value_torch(points).min(dim=-1).values
