"""The observation encoder: an MLP over the flattened observation window → conditioning vector C.

Computed once per plan and reused at every reverse step (FiLM in every U-Net block reads it),
so the U-Net itself stays small (Sec. II-D).
"""

from __future__ import annotations

import torch
from torch import nn

from dsafe_agents.diffusion.unet import Mish


class ObservationEncoder(nn.Module):
    """``(B, t_obs, F)`` per-step features → ``(B, cond_dim)`` via Linear-Mish-Linear-Mish-Linear.

    With ``step_dim > 0`` each step's features first pass one Linear-Mish shared by all steps (``F → step_dim``),
    so the MLP reads ``t_obs * step_dim`` numbers instead of ``t_obs * F`` (with the 128-wide visual latent, F is
    136): fewer weights per step, the same for every step. ``step_dim = 0``: the window is flattened as it is.
    """

    def __init__(self, t_obs: int, feature_dim: int, cond_dim: int = 128, hidden: int = 256,
                 step_dim: int = 0) -> None:
        super().__init__()
        if min(t_obs, feature_dim, cond_dim, hidden) < 1 or step_dim < 0:
            raise ValueError(
                f"t_obs, feature_dim, cond_dim, hidden must be >= 1 and step_dim >= 0, got {t_obs}, {feature_dim}, "
                f"{cond_dim}, {hidden}, {step_dim}"
            )
        self.t_obs, self.feature_dim = t_obs, feature_dim
        self.step = nn.Sequential(nn.Linear(feature_dim, step_dim), Mish()) if step_dim else None
        self.net = nn.Sequential(
            nn.Linear(t_obs * (step_dim or feature_dim), hidden),
            Mish(),
            nn.Linear(hidden, hidden),
            Mish(),
            nn.Linear(hidden, cond_dim),
        )

    def forward(self, features: torch.Tensor) -> torch.Tensor:
        if features.shape[1:] != (self.t_obs, self.feature_dim):
            raise ValueError(f"expected features (B, {self.t_obs}, {self.feature_dim}), got {tuple(features.shape)}")
        if self.step is not None:
            features = self.step(features)
        return self.net(features.flatten(1))
