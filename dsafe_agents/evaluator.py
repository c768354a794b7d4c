"""The evaluator p_θH(Â^H | O_t, A^H_t): the multimodal human-intent predictor (Eq. 1, 8) and its metrics.

It conditions on the observation history (state + visual latent per step) and the past human
actions; defaults t_obs = 20, t_pred = 30 (Sec. II-G). Metrics: minADE-K and minAOE-K of
Sec. IV-A, computed on plans rolled out to poses by the kinematic surrogate.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch

from dsafe_agents.policy import DiffusionPolicy, PolicyConfig


@dataclass(frozen=True)
class EvaluatorConfig(PolicyConfig):
    """:class:`~dsafe_agents.policy.PolicyConfig` with the evaluator's defaults (Sec. II-G).

    Attributes:
        t_obs: observation / past-action window (paper: 20).
        t_pred: predicted human-intent horizon (paper: 30).
        use_action_history: condition on A^H_t (paper: yes; Table I "w/o action" sets False).
        obs_step_dim: each step's features through a shared 32-wide layer before the window's MLP (Table I
            "flat window" sets 0, the paper's MLP over the flattened window).
    """

    t_obs: int = 20
    t_pred: int = 30
    use_action_history: bool = True
    obs_step_dim: int = 32


class Evaluator(DiffusionPolicy):
    """Human-intent predictor; ``sample(obs_window, action_window, n)`` draws n intent plans (Eq. 8)."""

    KIND = "evaluator"
    CONFIG_CLS = EvaluatorConfig


def _wrap(a: torch.Tensor) -> torch.Tensor:
    return torch.remainder(a + torch.pi, 2 * torch.pi) - torch.pi


def min_ade_k(pred_xy: torch.Tensor, true_xy: torch.Tensor) -> torch.Tensor:
    """minADE-K (Sec. IV-A): ``min_k mean_t ||p̂_{k,t} − p_t||``.

    ``pred_xy (B, K, T, 2)`` sampled positions, ``true_xy (B, T, 2)`` recorded ones → ``(B,)``.
    """
    pred_xy, true_xy = torch.as_tensor(pred_xy), torch.as_tensor(true_xy)
    if pred_xy.ndim != 4 or true_xy.shape != (pred_xy.shape[0], *pred_xy.shape[2:]):
        raise ValueError(
            f"expected pred (B, K, T, 2) and true (B, T, 2), got {tuple(pred_xy.shape)}, {tuple(true_xy.shape)}"
        )
    return (pred_xy - true_xy[:, None]).norm(dim=-1).mean(-1).min(-1).values


def min_aoe_k(pred_theta: torch.Tensor, true_theta: torch.Tensor) -> torch.Tensor:
    """minAOE-K (Sec. IV-A): ``min_k mean_t |wrap(θ̂_{k,t} − θ_t)|`` in rad; ``(B, K, T)``, ``(B, T)`` → ``(B,)``."""
    pred_theta, true_theta = torch.as_tensor(pred_theta), torch.as_tensor(true_theta)
    if pred_theta.ndim != 3 or true_theta.shape != (pred_theta.shape[0], pred_theta.shape[2]):
        raise ValueError(
            f"expected pred (B, K, T) and true (B, T), got {tuple(pred_theta.shape)}, {tuple(true_theta.shape)}"
        )
    return _wrap(pred_theta - true_theta[:, None]).abs().mean(-1).min(-1).values
