"""DDPM forward process, Tweedie estimate, posterior mean, reverse step and ε-prediction loss (Sec. II-D, II-E).

The reverse chains that run these steps are the samplers of :mod:`dsafe_agents.diffusion.sampler`.

All functions work on plans ``x`` of any shape ``(B, ...)`` (here ``(B, t_pred, 2)``
in normalised action space) and a step ``k`` that is either a Python int (the same
step for the whole batch) or a long tensor ``(B,)``. Step indexing follows
:mod:`dsafe_agents.diffusion.schedule`: ``k = 1..K`` for noisy plans, ``k = 0`` clean.
"""

from __future__ import annotations

from collections.abc import Callable

import torch

from dsafe_agents.diffusion.schedule import CosineSchedule

EpsFn = Callable[[torch.Tensor, int], torch.Tensor]
Guidance = Callable[[torch.Tensor, torch.Tensor, int], torch.Tensor]


def coef_at(coef: torch.Tensor, k: int | torch.Tensor, x: torch.Tensor) -> torch.Tensor:
    """``coef[k]`` shaped to broadcast against ``x`` (scalar for int k, (B,1,..) for tensor k)."""
    if isinstance(k, torch.Tensor) and k.ndim > 0:
        c = coef.to(x.device)[k.to(x.device).long()]
        return c.to(x.dtype).reshape(-1, *([1] * (x.ndim - 1)))
    return coef[int(k)].to(device=x.device, dtype=x.dtype)


def q_sample(x0: torch.Tensor, k: int | torch.Tensor, noise: torch.Tensor, schedule: CosineSchedule) -> torch.Tensor:
    """Closed-form forward process (Eq. 13): ``x^k = √ᾱ_k x^0 + √(1 − ᾱ_k) ξ``.

    ``k = 0`` returns ``x0`` unchanged (ᾱ_0 = 1), so partial diffusion with ρ = 0 keeps the plan.
    """
    schedule.check_step(k, allow_zero=True)
    return coef_at(schedule.sqrt_alpha_bars, k, x0) * x0 + coef_at(schedule.sqrt_one_minus_alpha_bars, k, x0) * noise


def q_step(x_prev: torch.Tensor, k: int | torch.Tensor, noise: torch.Tensor, schedule: CosineSchedule) -> torch.Tensor:
    """One forward step ``x^k = √α_k x^{k-1} + √β_k ξ`` (the single-step kernel that Eq. 13 composes)."""
    schedule.check_step(k)
    return coef_at(schedule.alphas, k, x_prev).sqrt() * x_prev + coef_at(schedule.betas, k, x_prev).sqrt() * noise


def tweedie_x0(x_k: torch.Tensor, eps: torch.Tensor, k: int | torch.Tensor, schedule: CosineSchedule) -> torch.Tensor:
    """Tweedie one-step clean-plan estimate (Eq. 10): ``x^{0|k} = (x^k − √(1 − ᾱ_k) ε) / √ᾱ_k``."""
    schedule.check_step(k, allow_zero=True)
    return (x_k - coef_at(schedule.sqrt_one_minus_alpha_bars, k, x_k) * eps) / coef_at(schedule.sqrt_alpha_bars, k, x_k)


def posterior_mean(
    x_k: torch.Tensor, eps: torch.Tensor, k: int | torch.Tensor, schedule: CosineSchedule
) -> torch.Tensor:
    """DDPM posterior mean (Eq. 11): ``μ = α_k (x^k − γ_k ε)`` with Eq. 7's α_k = 1/√α_k, γ_k = β_k/√(1−ᾱ_k)."""
    schedule.check_step(k)
    return coef_at(schedule.mean_coef, k, x_k) * (x_k - coef_at(schedule.gammas, k, x_k) * eps)


def reverse_step(
    x_k: torch.Tensor,
    eps: torch.Tensor,
    k: int | torch.Tensor,
    noise: torch.Tensor,
    schedule: CosineSchedule,
    guidance_step: torch.Tensor | None = None,
) -> torch.Tensor:
    """One reverse (denoising) step (Eq. 7): ``x^{k-1} = α_k (x^k − γ_k ε) + σ_k z``.

    With ``guidance_step`` (``λ(k) ∇J_safe``, and any other guidance term) it is the safety-guided step of
    Eq. 12: ``x^{k-1} = μ_C + λ(k) ∇J_safe + σ_k z``. ``σ_1 = 0``, so the last step (k = 1) returns the
    (guided) posterior mean whatever ``noise`` is.
    """
    mean = posterior_mean(x_k, eps, k, schedule)
    if guidance_step is not None:
        mean = mean + guidance_step
    return mean + coef_at(schedule.sigmas, k, x_k) * noise


def epsilon_loss(
    eps_fn: Callable[[torch.Tensor, torch.Tensor], torch.Tensor],
    x0: torch.Tensor,
    schedule: CosineSchedule,
    generator: torch.Generator | None = None,
    reduction: str = "mean",
) -> torch.Tensor:
    """The ε-prediction (simplified ELBO) loss ``E_{k,ξ} ||ξ − ε_θ(x^k, k)||²`` (Ho et al.; Sec. II-G).

    Draws ``k ~ U{1..K}`` per sample and ``ξ ~ N(0, I)`` from ``generator``, forms ``x^k`` with
    :func:`q_sample` (Eq. 13) and compares ``eps_fn(x^k, k)`` with ``ξ``. ``eps_fn`` takes a long
    tensor of steps ``(B,)``. ``reduction="none"`` returns the per-sample loss ``(B,)``.
    """
    b = x0.shape[0]
    drawn_on = generator.device if generator is not None else x0.device  # a CPU generator serves a GPU model too
    k = torch.randint(1, schedule.K + 1, (b,), generator=generator, device=drawn_on).to(x0.device)
    noise = torch.randn(x0.shape, generator=generator, device=drawn_on, dtype=x0.dtype).to(x0.device)
    pred = eps_fn(q_sample(x0, k, noise, schedule), k)
    per = ((pred - noise) ** 2).reshape(b, -1).mean(1)
    if reduction == "none":
        return per
    if reduction != "mean":
        raise ValueError(f"reduction must be 'mean' or 'none', got {reduction!r}")
    return per.mean()
