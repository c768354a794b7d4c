"""Horizon certificate and the probabilistic risk trigger (paper Sec. II-A, Eq. 3-4).

Each candidate plan is rolled out through the kinematic surrogate ``F_hat``
and scored by the lowest certificate value it reaches (Eq. 3); the risk score
is the fraction of the evaluator's ``N`` human-intent samples whose horizon
certificate is non-positive (Eq. 4); assistance triggers when it exceeds ``η``.

Two options beyond the paper (both off by default, chosen by ``dsafe
calibrate-trigger``): a ``margin`` (a plan counts as unsafe when its rollout
comes within ``margin`` world units of the safe set's boundary, so the score
rises before the boundary is reached), and the *inaction* hypothesis: the
human's current command held over the horizon is scored too, and if it leaves
the safe set the score is 1. The evaluator predicts what humans usually do,
which includes reacting in time; a lapse or a late-seen obstacle is exactly
the case where the human does not, and holding the command is its rollout.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import torch


@dataclass
class RiskConfig:
    """Risk trigger settings (paper Sec. II-G defaults).

    Attributes:
        num_samples: N, evaluator samples per assessment (paper: 15; >= 1).
        threshold: η in (0, 1); assistance triggers when the risk score exceeds it (paper: 0.5).
        horizon: steps of each plan that Eq. 3 scores; ``None`` is the whole plan (the paper's
            t_pred = 30). A shorter one keeps the check where the surrogate is accurate.
        margin: a plan is unsafe when its horizon certificate is <= ``margin`` (world units, >= 0; the paper 0).
        inaction: also score the human's current command held over the horizon; unsafe gives score 1.
    """

    num_samples: int = 15
    threshold: float = 0.5
    horizon: int | None = None
    margin: float = 0.0
    inaction: bool = False

    def __post_init__(self) -> None:
        if isinstance(self.num_samples, bool) or int(self.num_samples) != self.num_samples or self.num_samples < 1:
            raise ValueError(f"num_samples (N) must be an integer >= 1, got {self.num_samples!r}")
        if not 0 < self.threshold < 1:
            raise ValueError(f"threshold (eta) must be in (0, 1), got {self.threshold!r}")
        if self.horizon is not None and (int(self.horizon) != self.horizon or self.horizon < 1):
            raise ValueError(f"risk horizon must be None or an integer >= 1, got {self.horizon!r}")
        if not self.margin >= 0:
            raise ValueError(f"risk margin must be >= 0 world units, got {self.margin!r}")


def rollout_positions(dynamics: Any, state: Any, plans: Any, prev_action: Any = None) -> torch.Tensor:
    """Positions ``(..., T, 2)`` reached by each plan ``(..., T, 2)`` through ``F_hat`` from ``state``."""
    plans = torch.as_tensor(plans, dtype=torch.float32)
    if not torch.isfinite(plans).all():
        raise ValueError("plans contain NaN or infinite actions")
    state = torch.as_tensor(state, dtype=torch.float32)
    prev = None if prev_action is None else torch.as_tensor(prev_action, dtype=torch.float32)
    return dynamics.rollout(state, plans, prev)[..., :2]


def horizon_certificate(
    certificate: Any, dynamics: Any, state: Any, plans: Any, prev_action: Any = None
) -> torch.Tensor:
    """Eq. 3: ``R(s_t, A) = min_k V(p_{t+k})`` over the plan's horizon, one value per plan ``(...,)``."""
    return certificate.value_torch(rollout_positions(dynamics, state, plans, prev_action)).min(dim=-1).values


def held_plan(action: Any, steps: int) -> torch.Tensor:
    """The inaction hypothesis: the human's current command ``action`` held for ``steps`` steps, ``(1, steps, 2)``."""
    return torch.as_tensor(action, dtype=torch.float32).reshape(1, 1, 2).expand(1, int(steps), 2)


def risk_score(min_certificate: torch.Tensor, margin: float = 0.0) -> float:
    """Eq. 4: the fraction of sampled plans with ``R <= margin`` (Monte-Carlo estimate; the paper's margin 0)."""
    r = torch.as_tensor(min_certificate)
    if r.numel() == 0:
        raise ValueError("risk_score needs at least one sampled plan")
    return float((r <= margin).float().mean())


@dataclass
class RiskAssessment:
    """Outcome of one risk assessment at a replanning instant."""

    score: float  # Eq. 4
    triggered: bool  # score > eta
    plans: torch.Tensor  # (N, T, 2) human-intent samples
    min_certificate: torch.Tensor  # (N,) Eq. 3 per sample
    positions: torch.Tensor  # (N, T, 2) their surrogate rollouts
    held_certificate: float | None = None  # Eq. 3 of the held command (``RiskConfig.inaction``), else None


def assess_risk(
    plans: torch.Tensor,
    certificate: Any,
    dynamics: Any,
    state: Any,
    config: RiskConfig,
    prev_action: Any = None,
    held_action: Any = None,
) -> RiskAssessment:
    """Score ``N`` human-intent plans (``(N, T, 2)``, e.g. from ``evaluator.sample``) against the certificate.

    ``held_action``: the human's current command, scored held over the horizon when ``config.inaction``.
    """
    plans = torch.as_tensor(plans, dtype=torch.float32)
    if plans.ndim != 3 or plans.shape[-1] != 2:
        raise ValueError(f"plans must have shape (N, T, 2), got {tuple(plans.shape)}")
    if config.horizon is not None:
        plans = plans[:, : config.horizon]
    held = None
    with torch.no_grad():
        pos = rollout_positions(dynamics, state, plans, prev_action)
        r = certificate.value_torch(pos).min(dim=-1).values
        if config.inaction:
            if held_action is None:
                raise ValueError("RiskConfig.inaction needs the human's current command (held_action)")
            held_plans = held_plan(held_action, plans.shape[1])
            held = float(horizon_certificate(certificate, dynamics, state, held_plans, prev_action)[0])
    score = risk_score(r, config.margin)
    if held is not None and held <= config.margin:
        score = 1.0
    return RiskAssessment(score, score > config.threshold, plans, r, pos, held)
