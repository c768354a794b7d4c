"""The cosine noise schedule of Nichol & Dhariwal and the per-step DDPM coefficients (Sec. II-D).

Indexing: every per-step tensor has length ``K + 1`` and is indexed by the
diffusion step ``k`` itself, ``k = 0 .. K``. Entry ``k = 0`` is the clean data:
``alpha_bars[0] = 1`` (``ᾱ_0 = 1``), ``alphas[0] = 1``, ``betas[0] = 0``; the
reverse coefficients at ``k = 0`` are placeholders (no step leaves ``x^0``):
``mean_coef[0] = 1``, ``gammas[0] = 0``, ``sigmas[0] = 0``.

Notation clash worth knowing: the paper writes the reverse step (Eq. 7) as
``x^{k-1} = α_k (x^k − γ_k ε) + σ_k z`` *and* defines ``ᾱ_k = ∏ α_i`` (Eq. 10),
where the ``α_i`` of the product are the usual DDPM ``α_i = 1 − β_i``. The Eq. 7
multiplier is therefore not that α but ``1/√α_k``. Here ``alphas`` is the DDPM
``α_k = 1 − β_k`` (the one in ᾱ) and the Eq. 7 multiplier is ``mean_coef``:

    mean_coef[k] = 1 / √α_k                               (Eq. 7's "α_k")
    gammas[k]    = β_k / √(1 − ᾱ_k)                       (Eq. 7's "γ_k")
    sigmas[k]    = √( β_k (1 − ᾱ_{k-1}) / (1 − ᾱ_k) )     (Eq. 7's "σ_k", the posterior std)
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import torch


@dataclass(frozen=True)
class ScheduleConfig:
    """Configuration of the cosine schedule.

    Attributes:
        num_steps: K, the number of diffusion steps (paper: 50).
        offset: the small offset ``s`` of the cosine schedule (Nichol & Dhariwal: 0.008).
        max_beta: upper clip of β_k, avoiding a singular last step (Nichol & Dhariwal: 0.999).
    """

    num_steps: int = 50
    offset: float = 0.008
    max_beta: float = 0.999

    def __post_init__(self) -> None:
        if int(self.num_steps) != self.num_steps or self.num_steps < 1:
            raise ValueError(f"num_steps must be an integer >= 1, got {self.num_steps!r}")
        if not self.offset > 0:
            raise ValueError(f"offset must be > 0, got {self.offset!r}")
        if not 0 < self.max_beta < 1:
            raise ValueError(f"max_beta must be in (0, 1), got {self.max_beta!r}")


class CosineSchedule:
    """Cosine schedule with K steps; per-step float32 tensors indexed by k = 0..K (see module doc).

    Attributes:
        K: number of diffusion steps.
        betas: β_k.
        alphas: α_k = 1 − β_k.
        alpha_bars: ᾱ_k = ∏_{i<=k} α_i, with ᾱ_0 = 1.
        sqrt_alpha_bars, sqrt_one_minus_alpha_bars: √ᾱ_k and √(1 − ᾱ_k) (Eq. 10, 13).
        mean_coef, gammas, sigmas: the Eq. 7 coefficients α_k, γ_k, σ_k of the paper.
    """

    def __init__(self, num_steps: int = 50, offset: float = 0.008, max_beta: float = 0.999) -> None:
        self.config = ScheduleConfig(num_steps, offset, max_beta)
        K = self.K = int(num_steps)
        k = torch.arange(K + 1, dtype=torch.float64)
        f = torch.cos((k / K + offset) / (1 + offset) * math.pi / 2) ** 2
        abar_cos = f / f[0]
        betas = torch.zeros(K + 1, dtype=torch.float64)
        betas[1:] = (1 - abar_cos[1:] / abar_cos[:-1]).clamp(max=max_beta)
        alphas = 1 - betas
        alpha_bars = torch.cumprod(alphas, 0)
        mean_coef = 1 / alphas.sqrt()
        gammas = torch.zeros_like(betas)
        gammas[1:] = betas[1:] / (1 - alpha_bars[1:]).sqrt()
        sigmas = torch.zeros_like(betas)
        sigmas[1:] = (betas[1:] * (1 - alpha_bars[:-1]) / (1 - alpha_bars[1:])).sqrt()
        f32 = torch.float32
        self.betas = betas.to(f32)
        self.alphas = alphas.to(f32)
        self.alpha_bars = alpha_bars.to(f32)
        self.sqrt_alpha_bars = alpha_bars.sqrt().to(f32)
        self.sqrt_one_minus_alpha_bars = (1 - alpha_bars).sqrt().to(f32)
        self.mean_coef = mean_coef.to(f32)
        self.gammas = gammas.to(f32)
        self.sigmas = sigmas.to(f32)

    def __repr__(self) -> str:
        c = self.config
        return f"CosineSchedule(num_steps={c.num_steps}, offset={c.offset}, max_beta={c.max_beta})"

    def check_step(self, k: int | torch.Tensor, allow_zero: bool = False) -> None:
        """Raise ValueError unless every k is in 1..K (0..K with ``allow_zero``)."""
        lo = 0 if allow_zero else 1
        kt = torch.as_tensor(k)
        if kt.numel() and (int(kt.min()) < lo or int(kt.max()) > self.K):
            raise ValueError(f"diffusion step k must be in {lo}..{self.K}, got {kt.tolist()}")

    def rho_to_step(self, rho: float) -> int:
        """The start step k_ρ = round(ρ K) of the partial-diffusion ratio ρ = k_ρ / K (Sec. II-E)."""
        if not 0.0 <= rho <= 1.0:
            raise ValueError(f"rho must be in [0, 1], got {rho!r}")
        return int(round(rho * self.K))
