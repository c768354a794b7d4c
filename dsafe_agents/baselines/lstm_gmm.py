"""LSTM-GMM baseline (Sec. IV-B; robomimic's BC-RNN-GMM): an LSTM over the window, a Gaussian mixture over the plan.

The LSTM reads the per-step features of the observation window (state features, visual
latent and, in the evaluator role, the past action, exactly the diffusion policy's inputs)
and its last hidden state parameterises a mixture of ``num_modes`` diagonal Gaussians over the
whole normalised future plan ``(t_pred * 2)``: mixture logits, means and standard deviations
(softplus + ``min_std``, as robomimic). Training minimises the negative log-likelihood of the
recorded plan; sampling draws a mode from the categorical, then the plan from that Gaussian.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import torch
import torch.nn.functional as F
from torch import nn

from dsafe_agents.baselines.base import BaselineConfig, BaselinePolicy, _positive_int
from dsafe_agents.policy import ACTION_DIM


@dataclass(frozen=True)
class LSTMGMMConfig(BaselineConfig):
    """:class:`BaselineConfig` plus the LSTM-GMM architecture.

    Attributes:
        num_modes: number of mixture components (pre-defined, as the paper notes; default 5).
        hidden: LSTM hidden size.
        num_layers: stacked LSTM layers.
        min_std: floor of each component's standard deviation (normalised action units).
        std_temperature: scale of the standard deviation at sampling time (1 = the fitted mixture).
    """

    num_modes: int = 5
    hidden: int = 128
    num_layers: int = 2
    min_std: float = 1e-3
    std_temperature: float = 1.0

    def __post_init__(self) -> None:
        super().__post_init__()
        for name in ("num_modes", "hidden", "num_layers"):
            _positive_int(name, getattr(self, name))
        if not (isinstance(self.min_std, (int, float)) and self.min_std > 0):
            raise ValueError(f"min_std must be > 0, got {self.min_std!r}")
        if not (isinstance(self.std_temperature, (int, float)) and self.std_temperature >= 0):
            raise ValueError(f"std_temperature must be >= 0, got {self.std_temperature!r}")


class LSTMGMM(BaselinePolicy):
    """LSTM encoder + GMM head over the normalised plan; ``sample(obs_window, action_window, n)``."""

    KIND = "lstm_gmm"
    CONFIG_CLS = LSTMGMMConfig

    def _build(self) -> None:
        c = self.config
        self.lstm = nn.LSTM(c.feature_dim, c.hidden, num_layers=c.num_layers, batch_first=True)
        d = c.t_pred * ACTION_DIM
        self.head = nn.Linear(c.hidden, c.num_modes * (1 + 2 * d))

    def mixture(self, feats: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """Mixture of a window batch: ``logits (B, M)``, ``mean (B, M, D)``, ``std (B, M, D)`` with D = t_pred * 2."""
        c = self.config
        out, _ = self.lstm(feats)
        h = self.head(out[:, -1])
        m, d = c.num_modes, c.t_pred * ACTION_DIM
        logits = h[:, :m]
        mean = h[:, m : m + m * d].reshape(-1, m, d)
        std = F.softplus(h[:, m + m * d :].reshape(-1, m, d)) + c.min_std
        return logits, mean, std

    def mode_weights(self, obs_window, action_window=None) -> torch.Tensor:
        """Mixture weights ``(B, M)`` (or ``(M,)`` for one window) of an observation window."""
        feats, batched = self._window(obs_window, action_window)
        with torch.no_grad():
            w = self.mixture(feats)[0].softmax(-1)
        return w if batched else w[0]

    def _loss_normalized(self, feats: torch.Tensor, x0: torch.Tensor) -> torch.Tensor:
        logits, mean, std = self.mixture(feats)
        x = x0.flatten(1)[:, None]  # (B, 1, D)
        comp = (-0.5 * ((x - mean) / std) ** 2 - std.log() - 0.5 * math.log(2 * math.pi)).sum(-1)  # (B, M)
        ll = torch.logsumexp(logits.log_softmax(-1) + comp, dim=-1)
        return -ll.mean() / x.shape[-1]  # per action dimension, so the scale does not grow with t_pred

    def _sample_normalized(self, feats: torch.Tensor, n: int, generator: torch.Generator | None) -> torch.Tensor:
        logits, mean, std = self.mixture(feats)
        b, m, d = mean.shape
        k = torch.multinomial(logits.softmax(-1), n, replacement=True, generator=generator)  # (B, n)
        mu = mean.gather(1, k[..., None].expand(b, n, d))
        sd = std.gather(1, k[..., None].expand(b, n, d))
        eps = torch.randn((b, n, d), generator=generator, device=mu.device)
        x = mu + self.config.std_temperature * sd * eps
        return x.reshape(b, n, self.config.t_pred, ACTION_DIM)
