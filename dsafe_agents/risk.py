"""Horizon certificate and the probabilistic risk trigger (paper Sec. II-A, Eq. 3-4).

Each candidate plan is rolled out through the kinematic surrogate ``F_hat``
and scored by the lowest certificate value it reaches (Eq. 3); the risk score
is the fraction of the evaluator's ``N`` human-intent samples whose horizon
certificate is non-positive (Eq. 4); assistance triggers when it exceeds ``η``.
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
    """

    num_samples: int = 15
    threshold: float = 0.5
    horizon: int | None = None

    def __post_init__(self) -> None:
        if isinstance(self.num_samples, bool) or int(self.num_samples) != self.num_samples or self.num_samples < 1:
            raise ValueError(f"num_samples (N) must be an integer >= 1, got {self.num_samples!r}")
        if not 0 < self.threshold < 1:
            raise ValueError(f"threshold (eta) must be in (0, 1), got {self.threshold!r}")
        if self.horizon is not None and (int(self.horizon) != self.horizon or self.horizon < 1):
            raise ValueError(f"risk horizon must be None or an integer >= 1, got {self.horizon!r}")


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


def risk_score(min_certificate: torch.Tensor) -> float:
    """Eq. 4: the fraction of sampled plans with ``R <= 0`` (Monte-Carlo estimate of the probability)."""
    r = torch.as_tensor(min_certificate)
    if r.numel() == 0:
        raise ValueError("risk_score needs at least one sampled plan")
    return float((r <= 0).float().mean())


@dataclass
class RiskAssessment:
    """Outcome of one risk assessment at a replanning instant."""

    score: float  # Eq. 4
    triggered: bool  # score > eta
    plans: torch.Tensor  # (N, T, 2) human-intent samples
    min_certificate: torch.Tensor  # (N,) Eq. 3 per sample
    positions: torch.Tensor  # (N, T, 2) their surrogate rollouts


def assess_risk(
    plans: torch.Tensor,
    certificate: Any,
    dynamics: Any,
    state: Any,
    config: RiskConfig,
    prev_action: Any = None,
) -> RiskAssessment:
    """Score ``N`` human-intent plans (``(N, T, 2)``, e.g. from ``evaluator.sample``) against the certificate."""
    plans = torch.as_tensor(plans, dtype=torch.float32)
    if plans.ndim != 3 or plans.shape[-1] != 2:
        raise ValueError(f"plans must have shape (N, T, 2), got {tuple(plans.shape)}")
    if config.horizon is not None:
        plans = plans[:, : config.horizon]
    with torch.no_grad():
        pos = rollout_positions(dynamics, state, plans, prev_action)
        r = certificate.value_torch(pos).min(dim=-1).values
    score = risk_score(r)
    return RiskAssessment(score, score > config.threshold, plans, r, pos)
