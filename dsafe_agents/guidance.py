"""Safety guidance of the copilot's reverse process (paper Sec. II-D, Eq. 5 and 12, Algorithm 1).

At every reverse step the Tweedie estimate of the clean plan (Eq. 10) is
rolled out from the current state through the differentiable surrogate
``F_hat``; the trajectory safety cost ``J_safe`` (Eq. 5) is evaluated on the
certificate by bilinear interpolation and differentiated by autograd; the
gradient, weighted by ``λ(k) = λ0 k / K``, is added to the DDPM posterior
mean (Eq. 12).

Where the gradient is taken and its units. The plan inside the model is
normalised (the copilot's action normaliser). ``J_safe`` is a function of the
real actions ``A = unnormalize(x)``; the gradient is taken with respect to the
*normalised* Tweedie estimate ``x^{0|k}`` (chain rule through the normaliser),
because that is the space the posterior mean lives in. With the raw
certificate (world units) that gradient is large and varies with speed: a
steering change early in a 15-step plan moves the car by tens of units by the
end of it. By default (``GuidanceConfig.normalize``) each plan's gradient is
divided by its RMS, so that ``λ0`` is the RMS size of the guidance step in
normalised action units (``λ0 = 0.2`` moves a plan by 0.2 at ``k = K``, by
``0.2 k / K`` after), independent of speed and horizon; ``normalize=False`` is
the literal Eq. 12 on the raw certificate, which the handover benchmark found
harmful here (docs/results.md).

``smoothness`` adds, beyond the paper, a step down the plan's squared action steps at every reverse
step (see :class:`GuidanceConfig`); ``certified_plan`` keeps an unsmoothed emergency level so that it
never stops the copilot from braking.

``cost="sum"`` is Eq. 5 (``Σ_i V``, which also pushes safe plans towards the
road's centre); ``cost="hinge"`` sums ``min(V - margin, 0)``, which leaves a
plan alone while all its rollout stays ``margin`` inside the safe set.

A gradient that is NaN or infinite never reaches the plan: that step is taken
without guidance and counted in :attr:`SafetyGuidance.skipped_steps`.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, replace
from typing import Any

import torch

from dsafe_agents.risk import rollout_positions


@dataclass
class GuidanceConfig:
    """Safety-guidance settings.

    Attributes:
        scale: λ0 of ``λ(k) = λ0 k / K`` (paper: 0.2); 0 disables guidance (the "w/o guide" ablation).
        cost: ``"sum"`` (Eq. 5, the default) or ``"hinge"`` (only the unsafe part of the rollout counts). Single
            guided plans with the sum cost get *less* safe as ρ rises (29 % unsafe at ρ = 1 against 15 %
            unguided), with the hinge they stay under 3 % (``benchmarks/guidance_sweep.py``,
            ``docs/results.md``); the wrapper's certificate check over several candidates hides the difference.
        margin: safety margin of the hinge cost, world units (>= 0).
        normalize: divide each plan's gradient by its RMS (see the module docstring); off is Eq. 12 as written.
        smoothness: μ in [0, 0.2), beyond the paper: every reverse step also moves the plan by ``-μ ∇S``, with
            ``S = Σ_i ||a_{i+1} - a_i||²`` (+ ``||a_0 - a_prev||²`` when the plan continues an executed one) in
            real action units, the squared steps whose norms Eq. 15 averages. Not scaled by ``k / K``: the last
            reverse steps are the ones that would otherwise restore the demonstrations' jerk. Below 0.2 the step
            is a stable smoothing (μ times the largest curvature of ``S``, 10, stays under 2). 0 (the default
            here) is Eq. 12 alone; the wrapper's default is 0.15 (``SharedAutonomyConfig.guidance``).
        continuation: weight ``w >= 0`` of the first step, ``w ||a_0 - a_prev||²``, in ``S`` (1: the same as the
            plan's own steps). The executed action changes by exactly that step at every replan, so a larger ``w``
            smooths what Eq. 15 scores without flattening the rest of the plan. It raises ``S``'s largest
            curvature to ``max(10, 5 + 2.5 w)``, and ``μ`` times it must stay under 2.
    """

    scale: float = 0.2
    cost: str = "sum"
    margin: float = 0.0
    normalize: bool = True
    smoothness: float = 0.0
    continuation: float = 1.0

    def __post_init__(self) -> None:
        if not (self.scale >= 0 and self.scale < float("inf")):
            raise ValueError(f"guidance scale (lambda0) must be a finite number >= 0, got {self.scale!r}")
        if self.cost not in ("sum", "hinge"):
            raise ValueError(f"guidance cost must be 'sum' or 'hinge', got {self.cost!r}")
        if not self.margin >= 0:
            raise ValueError(f"guidance margin must be >= 0, got {self.margin!r}")
        if not 0.0 <= self.continuation < float("inf"):
            raise ValueError(f"guidance continuation must be a finite number >= 0, got {self.continuation!r}")
        bound = 2.0 / smoothness_curvature(self.continuation)  # μ times S's largest curvature must stay under 2
        if not 0.0 <= self.smoothness < bound:
            raise ValueError(f"guidance smoothness must be in [0, {bound:.4g}) with continuation "
                             f"{self.continuation!r} (larger is unstable), got {self.smoothness!r}")


def smoothness_curvature(continuation: float) -> float:
    """A bound on ``S``'s largest curvature: Gershgorin on its Hessian, with a 1.25 margin for the action scale."""
    return 1.25 * max(8.0, 4.0 + 2.0 * float(continuation))


def guidance_weight(k: int, num_steps: int, scale: float) -> float:
    """``λ(k) = λ0 · k / K`` (Eq. 12): strongest at high noise, zero at ``k = 0``."""
    return scale * k / num_steps


def safety_cost(
    certificate: Any, dynamics: Any, state: Any, plans: torch.Tensor, prev_action: Any = None,
    cost: str = "sum", margin: float = 0.0,
) -> torch.Tensor:
    """Eq. 5: ``J_safe(A) = Σ_{i=1}^{t_pred} V(p_{t+i})`` per plan ``(...,)``, differentiable in ``plans``.

    ``cost="hinge"`` gives ``Σ_i min(V(p_{t+i}) - margin, 0)`` instead.
    """
    v = certificate.value_torch(rollout_positions(dynamics, state, plans, prev_action))
    if cost == "hinge":
        v = torch.clamp(v - margin, max=0.0)
    return v.sum(dim=-1)


class SafetyGuidance:
    """The guidance term of Eq. 12 as a callable for ``sample_loop(..., guidance=...)``.

    Args:
        certificate: the map's safety certificate (``value_torch``).
        dynamics: the surrogate ``F_hat`` (``rollout``).
        state: the current env state ``[x, y, theta, vx, vy]``.
        unnormalize: maps normalised plans to real actions (differentiable).
        num_steps: K of the schedule.
        config: :class:`GuidanceConfig`.
        prev_action: the action applied before the plan starts (initial wheel angle).
        continue_from: the executed action the plan continues, for ``smoothness``'s first step (None: the plan's
            first action is free, e.g. at a hard switch or with no executed action yet).
    """

    def __init__(
        self,
        certificate: Any,
        dynamics: Any,
        state: Any,
        unnormalize: Callable[[torch.Tensor], torch.Tensor],
        num_steps: int,
        config: GuidanceConfig | None = None,
        prev_action: Any = None,
        continue_from: Any = None,
    ) -> None:
        self.certificate = certificate
        self.dynamics = dynamics
        self.state = torch.as_tensor(state, dtype=torch.float32)
        if self.state.shape != (5,) or not torch.isfinite(self.state).all():
            raise ValueError(f"state must be a finite (5,) vector [x, y, theta, vx, vy], got {self.state.tolist()}")
        self.prev_action = None if prev_action is None else torch.as_tensor(prev_action, dtype=torch.float32)
        self.continue_from = None if continue_from is None else torch.as_tensor(continue_from, dtype=torch.float32)
        self.unnormalize = unnormalize
        self.num_steps = int(num_steps)
        self.config = config or GuidanceConfig()
        self.skipped_steps = 0
        self.calls = 0

    def gradient(self, x0_hat: torch.Tensor) -> torch.Tensor:
        """``∇_{x^{0|k}} J_safe(unnormalize(x^{0|k}))`` for each plan of the batch (Alg. 1, lines 8-10)."""
        with torch.enable_grad():
            x = x0_hat.detach().clone().requires_grad_(True)
            j = safety_cost(
                self.certificate, self.dynamics, self.state, self.unnormalize(x), self.prev_action,
                self.config.cost, self.config.margin,
            )
            (g,) = torch.autograd.grad(j.sum(), x)
        return g

    def unsmoothed(self) -> SafetyGuidance:
        """The same guidance without its smoothness term (``certified_plan``'s emergency level)."""
        return SafetyGuidance(self.certificate, self.dynamics, self.state, self.unnormalize, self.num_steps,
                              replace(self.config, smoothness=0.0), self.prev_action)

    def smoothness_gradient(self, x0_hat: torch.Tensor) -> torch.Tensor:
        """``∇_x S``, ``S = Σ_i ||a_{i+1} - a_i||² + w ||a_0 - a_prev||²`` in real action units (Eq. 15's steps)."""
        with torch.enable_grad():
            x = x0_hat.detach().clone().requires_grad_(True)
            a = self.unnormalize(x)
            s = (a[..., 1:, :] - a[..., :-1, :]).pow(2).sum(dim=(-1, -2))
            if self.continue_from is not None:
                s = s + self.config.continuation * (a[..., 0, :] - self.continue_from).pow(2).sum(dim=-1)
            (g,) = torch.autograd.grad(s.sum(), x)
        return g

    def __call__(self, x_k: torch.Tensor, x0_hat: torch.Tensor, k: int) -> torch.Tensor:
        self.calls += 1
        lam = guidance_weight(k, self.num_steps, self.config.scale)
        mu = self.config.smoothness
        if lam == 0.0 and mu == 0.0:
            return torch.zeros_like(x_k)
        if not torch.isfinite(x0_hat).all():
            self.skipped_steps += 1
            return torch.zeros_like(x_k)
        smooth = -mu * self.smoothness_gradient(x0_hat) if mu > 0 else torch.zeros_like(x_k)
        if lam == 0.0:
            return smooth
        g = self.gradient(x0_hat)
        if not torch.isfinite(g).all():
            self.skipped_steps += 1
            return torch.zeros_like(x_k)
        if self.config.normalize:
            rms = g.pow(2).flatten(1).mean(1).sqrt().clamp_min(1e-8)
            g = g / rms.reshape(-1, *([1] * (g.ndim - 1)))
            # a plan whose cost is flat (e.g. hinge cost, already safe) gets no push
            g = torch.where(rms.reshape(-1, *([1] * (g.ndim - 1))) > 1e-7, g, torch.zeros_like(g))
        return lam * g + smooth
