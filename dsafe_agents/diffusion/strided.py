"""Strided (DDIM-style) reverse process: the documented faster path of the replanning loop.

The paper runs all K = 50 reverse steps (Eq. 7 / 12). A DDIM update (Song et
al., 2021) jumps from step ``k`` to any ``k' < k`` with the same trained
ε-network, so a plan needs only ``num_steps`` network calls:

    x^{0|k} = (x^k − √(1 − ᾱ_k) ε) / √ᾱ_k                          (Tweedie, Eq. 10)
    x^{k'}  = √ᾱ_{k'} x^{0|k} + √(1 − ᾱ_{k'} − σ²) ε + σ z,
    σ       = η √((1 − ᾱ_{k'}) / (1 − ᾱ_k)) √(1 − ᾱ_k / ᾱ_{k'})

``eta = 0`` is deterministic DDIM, ``eta = 1`` matches DDPM's variance. With
``clip`` the Tweedie estimate is clamped to the normalised action range and ε
recomputed from it: the cosine schedule's ``ᾱ_K`` is about 1e-6, so the first
jump divides the network's residual error by ``√ᾱ_K ≈ 1e-3`` and an unclipped
estimate is far outside the data (``benchmarks/sampler_quality.py``: first-action
steering error 0.38 unclipped, 0.020 clipped, 0.027 for the full DDPM chain on
held-out expert windows). The
guidance term (Eq. 12's ``λ(k) ∇J``) is added to every strided update, so the
guided copilot and partial diffusion (start at ``k_ρ``) work unchanged. Its
effect on plan quality and handover success is measured by the benchmarks,
not assumed.
"""

from __future__ import annotations

import torch

from dsafe_agents.diffusion.sampling import EpsFn, Guidance, tweedie_x0
from dsafe_agents.diffusion.schedule import CosineSchedule


def strided_steps(k_start: int, num_steps: int) -> list[int]:
    """Evenly spaced steps ``k_start = k_0 > k_1 > ... > k_n = 0`` with at most ``num_steps`` jumps."""
    if int(num_steps) != num_steps or num_steps < 1:
        raise ValueError(f"num_steps must be an integer >= 1, got {num_steps!r}")
    n = min(int(num_steps), int(k_start))
    if n == 0:
        return [int(k_start)]
    ks = torch.linspace(float(k_start), 0.0, n + 1).round().long().tolist()
    out = [ks[0]]
    for k in ks[1:]:
        if k < out[-1]:
            out.append(k)
    return out


def strided_sample_loop(
    eps_fn: EpsFn,
    x_start: torch.Tensor,
    k_start: int,
    schedule: CosineSchedule,
    num_steps: int = 10,
    generator: torch.Generator | None = None,
    guidance: Guidance | None = None,
    eta: float = 0.0,
    clip: bool = False,
) -> torch.Tensor:
    """Reverse chain from ``x^{k_start}`` to ``x^0`` in ``num_steps`` strided DDIM updates."""
    if int(k_start) != k_start or not 0 <= k_start <= schedule.K:
        raise ValueError(f"k_start must be an integer in 0..{schedule.K}, got {k_start!r}")
    if not 0.0 <= eta <= 1.0:
        raise ValueError(f"eta must be in [0, 1], got {eta!r}")
    ks = strided_steps(int(k_start), num_steps)
    ab = schedule.alpha_bars.to(x_start.dtype)
    x = x_start
    for k, k_next in zip(ks[:-1], ks[1:], strict=True):
        with torch.no_grad():
            eps = eps_fn(x, k)
            x0 = tweedie_x0(x, eps, k, schedule)
            if clip:
                x0 = x0.clamp(-1.0, 1.0)
                eps = (x - ab[k].sqrt() * x0) / (1 - ab[k]).sqrt()
        a_k, a_n = ab[k], ab[k_next]
        sigma = eta * torch.sqrt((1 - a_n) / (1 - a_k)) * torch.sqrt(1 - a_k / a_n)
        x_new = a_n.sqrt() * x0 + torch.sqrt((1 - a_n - sigma**2).clamp(min=0)) * eps
        if eta > 0 and k_next > 0:
            x_new = x_new + sigma * torch.randn(x.shape, generator=generator, dtype=x.dtype)
        if guidance is not None:
            x_new = x_new + guidance(x, x0, k).detach()
        x = x_new
    return x


def sample_policy(
    policy,
    obs_window,
    action_window=None,
    n: int = 15,
    generator: torch.Generator | None = None,
    num_steps: int | None = None,
) -> torch.Tensor:
    """``policy.sample`` with an optional strided chain: ``(n, t_pred, 2)`` plans in real action units.

    ``num_steps=None`` is the policy's own full K-step DDPM chain; an int runs
    :func:`strided_sample_loop` with that many network calls.
    """
    if num_steps is None:
        return policy.sample(obs_window, action_window, n=n, generator=generator)
    with torch.no_grad():
        cond = policy.encode_condition(obs_window, action_window)
        x = torch.randn((cond.shape[0] * n, policy.config.t_pred, 2), generator=generator)
        x0 = strided_sample_loop(policy.eps_fn(cond), x, policy.schedule.K, policy.schedule, num_steps, generator,
                                 clip=bool(policy.config.clip_sample))
        if policy.config.clip_sample:
            x0 = x0.clamp(-1, 1)
        a = policy.unnormalize_actions(x0)
    return a if cond.shape[0] > 1 else a.reshape(n, policy.config.t_pred, 2)
