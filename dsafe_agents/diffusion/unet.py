"""The conditional 1-D U-Net ε_θ(C, x^k, k) of Sec. II-D.

Residual blocks of two convolutions (Conv1d → GroupNorm → Mish), FiLM conditioning
(a per-channel scale and bias computed from the conditioning vector and the
sinusoidal diffusion-step embedding), down-sampling with skip connections and
up-sampling back to the horizon. Horizons that are not a multiple of the
down-sampling factor are padded (edge replicate) and the output is cropped.
The conditioning vector ``C`` comes from a separate observation encoder
(:mod:`dsafe_agents.models.obs_encoder`), computed once per plan.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import torch
import torch.nn.functional as F
from torch import nn


@dataclass(frozen=True)
class UNetConfig:
    """Architecture of the 1-D U-Net.

    Attributes:
        channels: channels per resolution level; one ×2 down-sampling between consecutive levels.
            Small by default for the latency target of the guided replanning loop.
        kernel_size: temporal kernel of every convolution (odd).
        n_groups: GroupNorm groups (must divide every entry of ``channels``).
        step_embed_dim: size of the sinusoidal diffusion-step embedding.
        blocks_per_level: residual blocks per level on the way down (and up).
        mid_blocks: residual blocks at the coarsest resolution between the two paths (0 allowed).
    """

    channels: tuple[int, ...] = (32, 64)
    kernel_size: int = 5
    n_groups: int = 8
    step_embed_dim: int = 32
    blocks_per_level: int = 1
    mid_blocks: int = 0

    def __post_init__(self) -> None:
        object.__setattr__(self, "channels", tuple(int(c) for c in self.channels))
        if not self.channels or any(c < 1 for c in self.channels):
            raise ValueError(f"channels must be a non-empty tuple of positive ints, got {self.channels!r}")
        if self.kernel_size < 1 or self.kernel_size % 2 == 0:
            raise ValueError(f"kernel_size must be a positive odd int, got {self.kernel_size!r}")
        if self.n_groups < 1 or any(c % self.n_groups for c in self.channels):
            raise ValueError(f"n_groups={self.n_groups!r} must divide every channel count {self.channels}")
        if self.step_embed_dim < 2 or self.step_embed_dim % 2:
            raise ValueError(f"step_embed_dim must be an even int >= 2, got {self.step_embed_dim!r}")
        if self.blocks_per_level < 1:
            raise ValueError(f"blocks_per_level must be >= 1, got {self.blocks_per_level!r}")
        if self.mid_blocks < 0:
            raise ValueError(f"mid_blocks must be >= 0, got {self.mid_blocks!r}")

    @property
    def downsample_factor(self) -> int:
        """The horizon is padded to a multiple of this."""
        return 2 ** (len(self.channels) - 1)


def sinusoidal_embedding(k: torch.Tensor, dim: int) -> torch.Tensor:
    """Sinusoidal position embedding of the diffusion step (Vaswani et al.; Sec. II-D): (B,) -> (B, dim)."""
    half = dim // 2
    freqs = torch.exp(-math.log(10000.0) * torch.arange(half, device=k.device, dtype=torch.float32) / max(half - 1, 1))
    ang = k.float()[:, None] * freqs[None]
    return torch.cat([ang.sin(), ang.cos()], dim=-1)


class Mish(nn.Module):
    """Mish ``x tanh(softplus(x))``, computed as ``x n / (n + 2)`` with ``n = e^x (e^x + 2)``.

    The same function as :class:`torch.nn.Mish` (to float32 rounding) but about 3× faster on CPU
    for the small tensors of this model, where the built-in kernel dominated the forward time.
    """

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        e = torch.exp(x.clamp(max=20.0))
        n = e * (e + 2)
        return x * n / (n + 2)


class ConvNormMish(nn.Sequential):
    """Conv1d → GroupNorm → Mish."""

    def __init__(self, c_in: int, c_out: int, kernel: int, groups: int) -> None:
        super().__init__(nn.Conv1d(c_in, c_out, kernel, padding=kernel // 2), nn.GroupNorm(groups, c_out), Mish())


class FiLMResBlock(nn.Module):
    """Residual block of two ConvNormMish; FiLM (scale, bias) from the conditioning after the first."""

    def __init__(self, c_in: int, c_out: int, cond_dim: int, kernel: int, groups: int) -> None:
        super().__init__()
        self.conv1 = ConvNormMish(c_in, c_out, kernel, groups)
        self.conv2 = ConvNormMish(c_out, c_out, kernel, groups)
        self.film = nn.Linear(cond_dim, 2 * c_out)
        self.skip = nn.Conv1d(c_in, c_out, 1) if c_in != c_out else nn.Identity()
        self.c_out = c_out

    def forward(self, x: torch.Tensor, cond: torch.Tensor) -> torch.Tensor:
        scale, bias = self.film(cond).unsqueeze(-1).chunk(2, dim=1)
        h = self.conv1(x) * (1 + scale) + bias
        return self.conv2(h) + self.skip(x)


class ConditionalUnet1D(nn.Module):
    """ε_θ: ``forward(x (B, T, A), k (B,) or int, cond (B, cond_dim)) -> (B, T, A)``.

    ``cond`` with batch 1 is broadcast over ``x``'s batch (one conditioning, many samples).
    """

    def __init__(self, action_dim: int, cond_dim: int, config: UNetConfig | None = None) -> None:
        super().__init__()
        cfg = self.config = config or UNetConfig()
        self.action_dim = action_dim
        e = cfg.step_embed_dim
        self.step_mlp = nn.Sequential(nn.Linear(e, 2 * e), Mish(), nn.Linear(2 * e, e))
        film_dim = e + cond_dim
        self.cond_act = Mish()
        kw = {"cond_dim": film_dim, "kernel": cfg.kernel_size, "groups": cfg.n_groups}
        chans = cfg.channels
        self.down = nn.ModuleList()
        c_prev = action_dim
        for c in chans:
            blocks = [FiLMResBlock(c_prev if i == 0 else c, c, **kw) for i in range(cfg.blocks_per_level)]
            self.down.append(nn.ModuleList(blocks))
            c_prev = c
        self.downsample = nn.ModuleList(nn.Conv1d(c, c, 3, stride=2, padding=1) for c in chans[:-1])
        self.mid = nn.ModuleList(FiLMResBlock(chans[-1], chans[-1], **kw) for _ in range(cfg.mid_blocks))
        self.upsample = nn.ModuleList(nn.ConvTranspose1d(c, c, 4, stride=2, padding=1) for c in chans[1:])
        self.up = nn.ModuleList()
        for i in range(len(chans) - 1, 0, -1):
            c_hi, c_lo = chans[i], chans[i - 1]
            blocks = [FiLMResBlock(c_hi + c_lo if j == 0 else c_lo, c_lo, **kw) for j in range(cfg.blocks_per_level)]
            self.up.append(nn.ModuleList(blocks))
        self.final = nn.Sequential(
            ConvNormMish(chans[0], chans[0], cfg.kernel_size, cfg.n_groups), nn.Conv1d(chans[0], action_dim, 1)
        )

    def forward(self, x: torch.Tensor, k: torch.Tensor | int, cond: torch.Tensor) -> torch.Tensor:
        b, t, a = x.shape
        if a != self.action_dim:
            raise ValueError(f"expected x of shape (B, T, {self.action_dim}), got {tuple(x.shape)}")
        if not isinstance(k, torch.Tensor) or k.ndim == 0:
            k = torch.full((b,), int(k), dtype=torch.long, device=x.device)
        emb = self.step_mlp(sinusoidal_embedding(k, self.config.step_embed_dim))
        if cond.shape[0] != b:
            cond = cond.expand(b, -1)
        if emb.shape[0] != b:
            emb = emb.expand(b, -1)
        c = self.cond_act(torch.cat([emb, cond], dim=-1))
        h = x.transpose(1, 2)
        f = self.config.downsample_factor
        pad = (-t) % f
        if pad:
            h = F.pad(h, (0, pad), mode="replicate")
        skips = []
        for i, blocks in enumerate(self.down):
            for blk in blocks:
                h = blk(h, c)
            if i < len(self.downsample):
                skips.append(h)
                h = self.downsample[i](h)
        for blk in self.mid:
            h = blk(h, c)
        for i, blocks in enumerate(self.up):
            h = self.upsample[len(self.upsample) - 1 - i](h)
            h = torch.cat([h, skips.pop()], dim=1)
            for blk in blocks:
                h = blk(h, c)
        h = self.final(h)
        return h[:, :, :t].transpose(1, 2)
