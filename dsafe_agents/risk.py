"""The horizon certificate of a plan and the Monte-Carlo risk score (paper Sec. II-A, Eq. 3-4).

Each candidate plan is rolled out through the kinematic surrogate ``F_hat`` and scored by the lowest
certificate value it reaches (Eq. 3); the risk score is the fraction of the evaluator's ``N``
human-intent samples whose horizon certificate is non-positive (Eq. 4). The trigger that turns the
score into a decision is :mod:`dsafe_agents.trigger`.

Two options beyond the paper: a ``margin`` (a plan counts as unsafe when its rollout comes within
``margin`` world units of the safe set's boundary, so the score rises before the boundary is reached),
and the *inaction* hypothesis: the human's current command held over the horizon is scored too, and if
it leaves the safe set the score is 1. The evaluator predicts what humans usually do, which includes
reacting in time; a lapse or a late-seen obstacle is exactly the case where the human does not, and
holding the command is its rollout.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np
import torch

from dsafe_agents.shipped import shipped_field

MAX_PER_UNIT = 10.0  # world units of margin per world unit of path (error_margin)
MAX_MARGIN = 100.0  # world units; the tracks are about 13 units wide


def finite_plans(plans: Any) -> torch.Tensor:
    """``plans`` as a float32 tensor; ValueError if any action is NaN or infinite."""
    plans = torch.as_tensor(plans, dtype=torch.float32)
    if not torch.isfinite(plans).all():
        raise ValueError("plans contain NaN or infinite actions")
    return plans


def rollout_poses(dynamics: Any, state: Any, plans: Any, prev_action: Any = None) -> torch.Tensor:
    """Poses ``(..., T, 3)`` ``[x, y, theta]`` reached by each plan ``(..., T, 2)`` through the surrogate from
    ``state``."""
    plans = finite_plans(plans)
    state = torch.as_tensor(state, dtype=torch.float32)
    prev = None if prev_action is None else torch.as_tensor(prev_action, dtype=torch.float32)
    return dynamics.rollout(state, plans, prev)[..., :3]


def rollout_positions(dynamics: Any, state: Any, plans: Any, prev_action: Any = None) -> torch.Tensor:
    """Positions ``(..., T, 2)`` reached by each plan ``(..., T, 2)`` through ``F_hat`` from ``state``."""
    return rollout_poses(dynamics, state, plans, prev_action)[..., :2]


def path_length(positions: torch.Tensor, start: Any) -> torch.Tensor:
    """World units covered by each rollout ``(..., T, 2)`` from ``start`` ``(..., 2)`` (``(...,)``)."""
    start = torch.as_tensor(start, dtype=positions.dtype)[..., None, :2].expand_as(positions[..., :1, :])
    return torch.cat([start, positions], dim=-2).diff(dim=-2).norm(dim=-1).sum(dim=-1)


def _check_rate(name: str, value: Any, limit: float, unit: str) -> None:
    """ValueError unless ``value`` is None or a number in [0, ``limit``] (a margin's growth, in ``unit``)."""
    if value is None:
        return
    if isinstance(value, bool) or not isinstance(value, (int, float)) or not 0 <= value <= limit:
        raise ValueError(f"{name} must be None or in [0, {limit:g}] ({unit}), got {value!r}")


def check_per_unit(name: str, value: Any) -> None:
    """ValueError unless ``value`` is None or a number in [0, MAX_PER_UNIT] (world units of margin per unit of path)."""
    _check_rate(name, value, MAX_PER_UNIT, "margin per world unit of path")


@dataclass(frozen=True)
class ReplanContext:
    """The car's situation at one replanning instant, as every check and plan of that replan reads it.

    The trigger (:class:`~dsafe_agents.trigger.Situation`) and the copilot's plan
    (:class:`~dsafe_agents.controller.selection.PlanRequest`) are both given this one object.

    Attributes:
        state: the car's state ``[x, y, theta, vx, vy]`` (world units, rad, units/s).
        certificate: the map's safety certificate ``V`` (Eq. 2).
        dynamics: the fitted surrogate ``F_hat`` the guidance differentiates through (Eq. 5).
        prev_action: the action executed at the previous step (None at the first step).
        check: the surrogate the recoverability check and the plan selection roll plans out through (None:
            ``dynamics``); :meth:`~dsafe_agents.trigger.RecoverySettings.check_dynamics` builds it.
    """

    state: Any
    certificate: Any
    dynamics: Any
    prev_action: Any = None
    check: Any = None

    @property
    def checker(self) -> Any:
        """The surrogate the certificate checks roll out through: ``check``, else ``dynamics``."""
        return self.dynamics if self.check is None else self.check


@dataclass(frozen=True)
class MarginConfig:
    """The ``margin`` section: how far inside the safe set ``V > 0`` each check stays, in world units.

    One section for every reader: the recoverability trigger's check (:mod:`dsafe_agents.trigger`), the plan
    selection (:mod:`dsafe_agents.controller.selection`), the room-to-drive-on test
    (:func:`~dsafe_agents.recovery.room_to_drive_on`), the guidance's hinge (:mod:`dsafe_agents.guidance`) and the
    risk trigger (Eq. 3-4).

    Attributes:
        clearance: a checked rollout must stay this far inside the safe set (0..100): a margin for the surrogate's
            error, the cap of :func:`error_margin`.
        per_unit: the margin grows by this much per world unit of path the rollout covers, up to ``clearance``
            (0..10; None: ``clearance`` whatever the path): a car pulling away from a standstill near the edge is not
            judged by a margin meant for a car at speed.
        hinge: ``None`` is Eq. 5 as written, ``J_safe = Σ_i V(p_{t+i})``; a distance ``h`` (0..100) makes the
            guidance's safety term ``Σ_i min(V(p_{t+i}) - h, 0)`` (beyond the paper): a plan whose rollout stays ``h``
            inside the safe set is left as the copilot drew it.
        risk: the risk trigger counts a human-intent plan as unsafe when its horizon certificate (Eq. 3) is at most
            this (0..100; the paper 0).
    """

    clearance: float = shipped_field("margin.clearance")
    per_unit: float | None = shipped_field("margin.per_unit")
    hinge: float | None = shipped_field("margin.hinge")
    risk: float = shipped_field("margin.risk")

    def __post_init__(self) -> None:
        for name in ("clearance", "risk"):
            _check_distance(f"margin.{name}", getattr(self, name))
        if self.hinge is not None:
            _check_distance("margin.hinge", self.hinge)
        check_per_unit("margin.per_unit", self.per_unit)

    @classmethod
    def paper(cls) -> MarginConfig:
        """Eq. 3-5 as written: no margin, no hinge (``V > 0`` is safe)."""
        return cls(clearance=0.0, per_unit=None, hinge=None, risk=0.0)

    def along(self, positions: torch.Tensor, start: Any) -> torch.Tensor:
        """The margin at each step of rollouts ``(..., T, 2)`` from ``start``: :func:`error_margin`."""
        return error_margin(positions, start, self.clearance, self.per_unit)


def _check_distance(name: str, value: Any) -> None:
    if isinstance(value, bool) or not isinstance(value, (int, float)) or not 0 <= value <= MAX_MARGIN:
        raise ValueError(f"{name} must be in [0, {MAX_MARGIN:g}] world units, got {value!r}")


def error_margin(positions: torch.Tensor, start: Any, margin: float | torch.Tensor,
                 per_unit: float | None) -> torch.Tensor:
    """The margin for ``F_hat``'s error over rollouts ``(..., T, 2)``: ``(..., T)`` world units, the same at every step.

    ``min(margin, per_unit * S)``, where ``S`` is the path length (world units) the rollout covers from ``start``
    ``(..., 2)``: the surrogate's position error grows with the distance it predicts over (``docs/guidance.md``),
    so a plan that barely moves, such as pulling away from a standstill, needs little margin, while a plan at
    speed gets the whole ``margin``. ``per_unit=None`` is ``margin`` whatever the path. ``margin`` is a number or
    a tensor that broadcasts against ``(..., 1)`` (one per rollout).
    """
    cap = torch.as_tensor(margin, dtype=positions.dtype)
    if per_unit is None:
        return torch.zeros(positions.shape[:-1], dtype=positions.dtype) + cap
    path = path_length(positions, start)[..., None]
    return torch.minimum(per_unit * path, cap).expand(positions.shape[:-1])


def certificate_clearance(
    certificate: Any, dynamics: Any, state: Any, plans: Any, prev_action: Any = None, *,
    margin: float | torch.Tensor, per_unit: float | None = None, substeps: int = 1,
) -> tuple[torch.Tensor, torch.Tensor]:
    """Eq. 3 and what it clears: ``(R, R - margin)`` per plan ``(...,)``, with ``R = min_k V(p_{t+k})`` and the
    clearance ``min_k (V(p_{t+k}) - m_k)`` over the :func:`error_margin` ``m_k``; a plan passes when its clearance
    is positive. With ``per_unit=None`` the clearance is ``R - margin``. ``substeps`` > 1 reads ``V`` along each
    step's path (:func:`path_values`)."""
    pos = rollout_positions(dynamics, state, plans, prev_action)
    return position_clearance(certificate, state, pos, margin=margin, per_unit=per_unit, substeps=substeps)


def position_clearance(certificate: Any, state: Any, positions: torch.Tensor, *, margin: float | torch.Tensor,
                       per_unit: float | None = None, substeps: int = 1) -> tuple[torch.Tensor, torch.Tensor]:
    """:func:`certificate_clearance` of rollouts already made: ``positions`` ``(..., T, 2)`` from ``state``."""
    start = torch.as_tensor(state, dtype=torch.float32)[..., :2]
    corner = start.reshape(*start.shape[:-1], *([1] * (positions.dim() - start.dim())), 2)
    v = path_values(certificate, corner, positions, substeps)
    m = error_margin(positions, start, margin, per_unit)
    return v.min(dim=-1).values, (v - m).min(dim=-1).values


def horizon_certificate(
    certificate: Any, dynamics: Any, state: Any, plans: Any, prev_action: Any = None
) -> torch.Tensor:
    """Eq. 3: ``R(s_t, A) = min_k V(p_{t+k})`` over the plan's horizon, one value per plan ``(...,)``."""
    return certificate.value_torch(rollout_positions(dynamics, state, plans, prev_action)).min(dim=-1).values


def held_plan(action: Any, steps: int) -> torch.Tensor:
    """The inaction hypothesis: the human's current command ``action`` held for ``steps`` steps, ``(1, steps, 2)``."""
    return torch.as_tensor(action, dtype=torch.float32).reshape(1, 1, 2).expand(1, int(steps), 2)


def risk_score(min_certificate: Any, margin: float = 0.0) -> Any:
    """Eq. 4: the fraction of sampled plans with ``R <= margin`` (Monte-Carlo estimate; the paper's margin 0).

    ``min_certificate`` is ``(N,)`` (one replan: a float) or ``(R, N)`` (R replans: an array ``(R,)``).
    """
    r = torch.as_tensor(min_certificate)
    if r.numel() == 0 or r.shape[-1] == 0:
        raise ValueError("risk_score needs at least one sampled plan")
    frac = (r <= margin).float().mean(dim=-1)
    return float(frac) if frac.ndim == 0 else frac.numpy()


def inaction_override(score: Any, held_certificate: Any, margin: float) -> Any:
    """The inaction hypothesis on top of Eq. 4: the score is 1 where the held command's certificate is ``<= margin``.

    Scalars or arrays of the same shape; ``held_certificate=None`` leaves the score as it is.
    """
    if held_certificate is None:
        return score
    out = np.where(np.asarray(held_certificate) <= margin, 1.0, score)
    return float(out) if out.ndim == 0 else out


@dataclass
class RiskAssessment:
    """Outcome of one risk assessment at a replanning instant."""

    score: float  # Eq. 4 (with the inaction hypothesis when asked for)
    plans: torch.Tensor  # (N, T, 2) human-intent samples, cut to the horizon
    min_certificate: torch.Tensor  # (N,) Eq. 3 per sample
    positions: torch.Tensor  # (N, T, 2) their surrogate rollouts
    held_certificate: float | None = None  # Eq. 3 of the held command (the inaction hypothesis), else None


def assess_risk(
    plans: torch.Tensor,
    certificate: Any,
    dynamics: Any,
    state: Any,
    *,
    horizon: int | None = None,
    margin: float = 0.0,
    inaction: bool = False,
    prev_action: Any = None,
    held_action: Any = None,
) -> RiskAssessment:
    """Score ``N`` human-intent plans (``(N, T, 2)``, e.g. from ``evaluator.sample``) against the certificate.

    ``horizon`` steps of each plan are scored (None: all); ``held_action`` is the human's current command,
    scored held over the horizon when ``inaction``.
    """
    plans = torch.as_tensor(plans, dtype=torch.float32)
    if plans.ndim != 3 or plans.shape[-1] != 2:
        raise ValueError(f"plans must have shape (N, T, 2), got {tuple(plans.shape)}")
    if horizon is not None:
        plans = plans[:, :horizon]
    held = None
    with torch.no_grad():
        pos = rollout_positions(dynamics, state, plans, prev_action)
        r = certificate.value_torch(pos).min(dim=-1).values
        if inaction:
            if held_action is None:
                raise ValueError("the inaction hypothesis needs the human's current command (held_action)")
            held_plans = held_plan(held_action, plans.shape[1])
            held = float(horizon_certificate(certificate, dynamics, state, held_plans, prev_action)[0])
    score = inaction_override(risk_score(r, margin), held, margin)
    return RiskAssessment(score, plans, r, pos, held)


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
