"""Samplers: the reverse chains that turn ``x^{k_start}`` into a plan ``x^0`` (Sec. II-D, Eq. 7-12).

Two chains sit behind one interface, :class:`Sampler`:

* :class:`DDPMSampler`, the paper's ancestral chain: every step ``k = k_start .. 1`` is
  :func:`~dsafe_agents.diffusion.process.reverse_step` (Eq. 7; Eq. 12 with guidance).
* :class:`DDIMSampler`, the strided chain (Song et al., 2021): it jumps from step ``k`` to ``k' < k``
  with the same ε-network, so a plan costs ``steps`` network calls instead of ``k_start``::

      x^{0|k} = (x^k − √(1 − ᾱ_k) ε) / √ᾱ_k                          (Tweedie, Eq. 10)
      x^{k'}  = √ᾱ_{k'} x^{0|k} + √(1 − ᾱ_{k'} − σ²) ε + σ z,
      σ       = η √((1 − ᾱ_{k'}) / (1 − ᾱ_k)) √(1 − ᾱ_k / ᾱ_{k'})

  ``eta = 0`` is deterministic DDIM. With ``clip`` the Tweedie estimate is clamped to the
  normalised action range and ε recomputed from it: the cosine schedule's ``ᾱ_K`` is about 1e-6,
  so the first jump would divide the network's residual error by ``√ᾱ_K ≈ 1e-3``.

Both add the guidance term (Eq. 12's ``λ(k) ∇J_safe``, :mod:`dsafe_agents.guidance`) to every update
and both start anywhere in ``0..K``, so partial diffusion (start at ``k_ρ``, Eq. 13) works with either.
A policy owns its sampler (:meth:`~dsafe_agents.policy.DiffusionPolicy.denoise`), and the sampler clamps
the final plan to the normalised action range once, when the policy asks for it (``clip``).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import ClassVar, Protocol

import torch

from dsafe_agents.diffusion.process import EpsFn, Guidance, coef_at, reverse_step, tweedie_x0
from dsafe_agents.diffusion.schedule import CosineSchedule
from dsafe_agents.shipped import shipped_field

MAX_STEPS = 1000  # a bound on any chain's network calls per plan (the schedules here have K = 50)


class Sampler(Protocol):
    """A reverse chain from ``x^{k_start}`` to ``x^0`` (normalised action space)."""

    def run(
        self,
        eps_fn: EpsFn,
        x_start: torch.Tensor,
        k_start: int,
        schedule: CosineSchedule,
        *,
        generator: torch.Generator | None = None,
        guidance: Guidance | None = None,
        clip: bool = False,
    ) -> torch.Tensor:
        """``x^0``, clamped to [-1, 1] when ``clip``; ``eps_fn(x_k, k)`` is the policy's ε_θ."""
        ...


def _check_start(k_start: int, schedule: CosineSchedule) -> int:
    if isinstance(k_start, bool) or int(k_start) != k_start or not 0 <= k_start <= schedule.K:
        raise ValueError(f"k_start must be an integer in 0..{schedule.K}, got {k_start!r}")
    return int(k_start)


class DDPMSampler:
    """The paper's chain: ``k_start`` ancestral steps of Eq. 7 (Eq. 12 with guidance)."""

    name: ClassVar[str] = "ddpm"

    def run(self, eps_fn, x_start, k_start, schedule, *, generator=None, guidance=None, clip=False):
        x = x_start
        for k in range(_check_start(k_start, schedule), 0, -1):
            with torch.no_grad():
                eps = eps_fn(x, k)
            step = None
            if guidance is not None:
                with torch.no_grad():
                    x0_hat = tweedie_x0(x, eps, k, schedule)
                step = guidance(x, x0_hat, k).detach()
            noise = torch.randn(x.shape, generator=generator, device=x.device, dtype=x.dtype)
            x = reverse_step(x, eps, k, noise, schedule, step)
        return x.clamp(-1, 1) if clip else x

    @classmethod
    def from_config(cls, config: SamplerConfig) -> DDPMSampler:
        return cls()

    def __repr__(self) -> str:
        return "DDPMSampler()"


def strided_steps(k_start: int, num_steps: int) -> list[int]:
    """Evenly spaced steps ``k_start = k_0 > k_1 > ... > k_n = 0`` with at most ``num_steps`` jumps."""
    if isinstance(num_steps, bool) or int(num_steps) != num_steps or not 1 <= num_steps <= MAX_STEPS:
        raise ValueError(f"num_steps must be an integer in 1..{MAX_STEPS}, got {num_steps!r}")
    n = min(int(num_steps), int(k_start))
    if n == 0:
        return [int(k_start)]
    ks = torch.linspace(float(k_start), 0.0, n + 1).round().long().tolist()
    out = [ks[0]]
    for k in ks[1:]:
        if k < out[-1]:
            out.append(k)
    return out


def ddim_step(
    x_k: torch.Tensor, eps: torch.Tensor, x0: torch.Tensor, k: int | torch.Tensor, k_next: int | torch.Tensor,
    schedule: CosineSchedule, *, eta: float = 0.0, noise: torch.Tensor | None = None,
) -> torch.Tensor:
    """One strided DDIM update ``x^k → x^{k'}`` from ε and the Tweedie estimate ``x0`` (module docstring); ``k`` and
    ``k_next`` are ints or long tensors ``(B,)``."""
    a_n = coef_at(schedule.alpha_bars, k_next, x_k)
    if eta == 0.0:  # σ = 0: the deterministic update, without computing σ
        return a_n.sqrt() * x0 + torch.sqrt((1 - a_n).clamp(min=0)) * eps
    a_k = coef_at(schedule.alpha_bars, k, x_k)
    sigma = eta * torch.sqrt((1 - a_n) / (1 - a_k)) * torch.sqrt(1 - a_k / a_n)
    x = a_n.sqrt() * x0 + torch.sqrt((1 - a_n - sigma**2).clamp(min=0)) * eps
    if noise is not None:
        x = x + sigma * noise
    return x


def ddim_jump(
    x_k: torch.Tensor, eps: torch.Tensor, k: int | torch.Tensor, k_next: int | torch.Tensor,
    schedule: CosineSchedule, *, clip: bool, eta: float = 0.0, noise: torch.Tensor | None = None,
) -> tuple[torch.Tensor, torch.Tensor]:
    """The whole deterministic part of a DDIM update: the Tweedie estimate (Eq. 10), clamped to [-1, 1] with ε
    recomputed from it when ``clip`` (module docstring), then :func:`ddim_step`. Returns ``(x^{k'}, x^{0|k})``, the
    estimate as the update used it. Differentiable in ``eps``."""
    x0 = tweedie_x0(x_k, eps, k, schedule)
    if clip:
        x0 = x0.clamp(-1.0, 1.0)
        eps = (x_k - coef_at(schedule.sqrt_alpha_bars, k, x_k) * x0) / coef_at(schedule.sqrt_one_minus_alpha_bars,
                                                                               k, x_k)
    return ddim_step(x_k, eps, x0, k, k_next, schedule, eta=eta, noise=noise), x0


@dataclass(frozen=True)
class DDIMSampler:
    """Strided DDIM in ``steps`` network calls (``sampler.steps``; ``eta`` in [0, 1]: 0 deterministic, 1 DDPM's
    variance)."""

    steps: int
    eta: float = 0.0
    name: ClassVar[str] = "ddim"

    def __post_init__(self) -> None:
        strided_steps(1, self.steps)  # validates steps
        if not 0.0 <= self.eta <= 1.0:
            raise ValueError(f"DDIM eta must be in [0, 1], got {self.eta!r}")

    @classmethod
    def from_config(cls, config: SamplerConfig) -> DDIMSampler:
        return cls(config.steps)

    def run(self, eps_fn, x_start, k_start, schedule, *, generator=None, guidance=None, clip=False):
        ks = strided_steps(_check_start(k_start, schedule), self.steps)
        x = x_start
        for k, k_next in zip(ks[:-1], ks[1:], strict=True):
            noise = None
            if self.eta > 0 and k_next > 0:
                noise = torch.randn(x.shape, generator=generator, dtype=x.dtype)
            with torch.no_grad():
                eps = eps_fn(x, k)
                x_new, x0 = ddim_jump(x, eps, k, k_next, schedule, clip=clip, eta=self.eta, noise=noise)
                if guidance is not None:
                    x_new = x_new + guidance(x, x0, k).detach()
            x = x_new
        return x.clamp(-1, 1) if clip else x


SAMPLERS: dict[str, type] = {DDPMSampler.name: DDPMSampler, DDIMSampler.name: DDIMSampler}


@dataclass(frozen=True)
class SamplerConfig:
    """Which reverse chain plans are drawn with (the ``sampler`` section of the shared-autonomy config).

    Attributes:
        kind: a name of :data:`SAMPLERS`: ``"ddpm"`` (the paper's K-step chain) or ``"ddim"`` (strided).
        steps: network calls per plan of ``"ddim"`` (1..1000; at most ``k_start`` are used); ignored by
            ``"ddpm"``.
    """

    kind: str = shipped_field("sampler.kind")
    steps: int = shipped_field("sampler.steps")

    def __post_init__(self) -> None:
        if self.kind not in SAMPLERS:
            raise ValueError(f"sampler.kind must be one of {sorted(SAMPLERS)}, got {self.kind!r}")
        s = self.steps
        if isinstance(s, bool) or not isinstance(s, int) or not 1 <= s <= MAX_STEPS:
            raise ValueError(f"sampler.steps must be an integer in 1..{MAX_STEPS}, got {s!r}")

    def build(self) -> Sampler:
        """The sampler this section describes."""
        return SAMPLERS[self.kind].from_config(self)
