"""Behavior Transformer baseline (Sec. IV-B; Shafiullah et al. 2022): k-means action bins + per-bin offsets.

Every normalised training plan (an action chunk of ``t_pred`` steps, flattened) is assigned
to the nearest of ``num_bins`` k-means centres fitted on the training set (:func:`kmeans`).
A small causal transformer reads the observation window (the diffusion policy's per-step
features as tokens, learned positions, causal mask); its output at the last step gives
categorical logits over the bins and an offset per bin. Loss: focal loss on the true bin
(``gamma``) plus ``offset_weight`` times the MSE of the true bin's offset to the residual
``plan - centre``. Sampling draws a bin from the categorical (with ``temperature``) and returns
``centre + offset`` of that bin.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
import torch.nn.functional as F
from torch import nn

from dsafe_agents.baselines.base import BaselineConfig, BaselinePolicy, _positive_int
from dsafe_agents.policy import ACTION_DIM


def kmeans(
    x: torch.Tensor, k: int, iters: int = 50, generator: torch.Generator | None = None
) -> tuple[torch.Tensor, torch.Tensor]:
    """Lloyd's k-means with k-means++ seeding on ``x (N, D)``: ``(centres (k, D), labels (N,))``.

    An empty cluster is re-seeded at the point farthest from its centre. ``k`` larger than the
    number of distinct points is allowed (duplicate centres stay duplicates).
    """
    x = torch.as_tensor(x, dtype=torch.float32)
    if x.ndim != 2 or len(x) == 0:
        raise ValueError(f"kmeans needs points (N, D) with N >= 1, got shape {tuple(x.shape)}")
    _positive_int("k", k)
    n = len(x)
    first = int(torch.randint(0, n, (1,), generator=generator))
    centres = [x[first]]
    d2 = ((x - centres[0]) ** 2).sum(-1)
    for _ in range(1, k):
        p = d2 / d2.sum() if d2.sum() > 0 else torch.full((n,), 1.0 / n)
        i = int(torch.multinomial(p, 1, generator=generator))
        centres.append(x[i])
        d2 = torch.minimum(d2, ((x - x[i]) ** 2).sum(-1))
    c = torch.stack(centres)
    labels = torch.zeros(n, dtype=torch.long)
    for it in range(iters):
        dist = torch.cdist(x, c)
        new = dist.argmin(1)
        if it > 0 and torch.equal(new, labels):
            break
        labels = new
        for j in range(k):
            m = labels == j
            if m.any():
                c[j] = x[m].mean(0)
            else:
                far = int(dist.min(1).values.argmax())
                c[j] = x[far]
    return c, torch.cdist(x, c).argmin(1)


def focal_loss(logits: torch.Tensor, target: torch.Tensor, gamma: float) -> torch.Tensor:
    """Mean focal loss ``-(1 - p_t)^gamma log p_t`` over a batch (gamma = 0 is cross-entropy)."""
    logp = logits.log_softmax(-1).gather(1, target[:, None])[:, 0]
    return (-((1 - logp.exp()) ** gamma) * logp).mean()


@dataclass(frozen=True)
class BETConfig(BaselineConfig):
    """:class:`BaselineConfig` plus the Behavior Transformer's architecture and losses.

    Attributes:
        num_bins: k-means action bins (pre-defined modes, as the paper notes).
        d_model: transformer width.
        num_layers: transformer layers.
        num_heads: attention heads (must divide d_model).
        dropout: dropout in the transformer.
        focal_gamma: focal-loss exponent on the bin classification (BET uses 2).
        offset_weight: weight of the offset MSE relative to the focal loss.
        temperature: softmax temperature of the bin distribution when sampling.
        kmeans_iters: Lloyd iterations when fitting the bins.
    """

    num_bins: int = 16
    d_model: int = 64
    num_layers: int = 2
    num_heads: int = 4
    dropout: float = 0.0
    focal_gamma: float = 2.0
    offset_weight: float = 100.0
    temperature: float = 1.0
    kmeans_iters: int = 50

    def __post_init__(self) -> None:
        super().__post_init__()
        for name in ("num_bins", "d_model", "num_layers", "num_heads", "kmeans_iters"):
            _positive_int(name, getattr(self, name))
        if self.d_model % self.num_heads:
            raise ValueError(f"num_heads ({self.num_heads}) must divide d_model ({self.d_model})")
        if not 0 <= self.dropout < 1:
            raise ValueError(f"dropout must be in [0, 1), got {self.dropout!r}")
        if self.focal_gamma < 0 or self.offset_weight < 0:
            raise ValueError(
                f"focal_gamma and offset_weight must be >= 0, got {self.focal_gamma}, {self.offset_weight}"
            )
        if not self.temperature > 0:
            raise ValueError(f"temperature must be > 0, got {self.temperature!r}")


class BehaviorTransformer(BaselinePolicy):
    """Causal transformer + (bin, offset) head over k-means action chunks; ``sample(obs_window, ..., n)``."""

    KIND = "bet"
    CONFIG_CLS = BETConfig

    def _build(self) -> None:
        c = self.config
        d = c.t_pred * ACTION_DIM
        self.embed = nn.Linear(c.feature_dim, c.d_model)
        self.pos = nn.Parameter(torch.zeros(1, c.t_obs, c.d_model))
        nn.init.normal_(self.pos, std=0.02)
        layer = nn.TransformerEncoderLayer(
            c.d_model, c.num_heads, 4 * c.d_model, c.dropout, activation="gelu", batch_first=True, norm_first=True
        )
        self.transformer = nn.TransformerEncoder(layer, c.num_layers, enable_nested_tensor=False)
        self.norm = nn.LayerNorm(c.d_model)
        self.bin_head = nn.Linear(c.d_model, c.num_bins)
        self.offset_head = nn.Linear(c.d_model, c.num_bins * d)
        self.register_buffer("centres", torch.zeros(c.num_bins, d))
        self.register_buffer("mask", nn.Transformer.generate_square_subsequent_mask(c.t_obs), persistent=False)

    def fit_data(self, future_action: torch.Tensor, generator: torch.Generator | None = None) -> None:
        """Fit the k-means bins on the normalised training plans ``(N, t_pred, 2)`` (real units in)."""
        x = self.normalize_actions(future_action).flatten(1)
        c, _ = kmeans(x, self.config.num_bins, self.config.kmeans_iters, generator)
        self.centres.copy_(c)

    def heads(self, feats: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """``logits (B, num_bins)`` and ``offsets (B, num_bins, t_pred * 2)`` of a feature window ``(B, t_obs, F)``."""
        h = self.transformer(self.embed(feats) + self.pos, mask=self.mask, is_causal=True)
        h = self.norm(h[:, -1])
        return self.bin_head(h), self.offset_head(h).reshape(len(h), self.config.num_bins, -1)

    def bin_weights(self, obs_window, action_window=None) -> torch.Tensor:
        """Bin probabilities ``(B, num_bins)`` (or ``(num_bins,)``) of an observation window."""
        feats, batched = self._window(obs_window, action_window)
        with torch.no_grad():
            w = self.heads(feats)[0].softmax(-1)
        return w if batched else w[0]

    def _loss_normalized(self, feats: torch.Tensor, x0: torch.Tensor) -> torch.Tensor:
        x = x0.flatten(1)
        target = torch.cdist(x, self.centres).argmin(1)
        logits, offsets = self.heads(feats)
        off = offsets.gather(1, target[:, None, None].expand(-1, 1, x.shape[1]))[:, 0]
        residual = x - self.centres[target]
        return focal_loss(logits, target, self.config.focal_gamma) + self.config.offset_weight * F.mse_loss(
            off, residual
        )

    def _sample_normalized(self, feats: torch.Tensor, n: int, generator: torch.Generator | None) -> torch.Tensor:
        logits, offsets = self.heads(feats)
        b, _, d = offsets.shape
        p = (logits / self.config.temperature).softmax(-1)
        k = torch.multinomial(p, n, replacement=True, generator=generator)  # (B, n)
        x = self.centres[k] + offsets.gather(1, k[..., None].expand(b, n, d))
        return x.reshape(b, n, self.config.t_pred, ACTION_DIM)
