"""Guidance of the copilot's reverse process (paper Sec. II-D, Eq. 5 and 12, Algorithm 1).

At every reverse step the sampler hands the guidance the noisy plan ``x^k`` and the Tweedie estimate
of the clean plan ``x^{0|k}`` (Eq. 10); the guidance returns a step that is added to the posterior mean
(Eq. 12). :class:`Guidance` is a sum of small terms, each a callable ``(estimate, k) -> step`` on the
estimate as float64 numpy (:class:`PlanEstimate`):

* :class:`SafetyTerm`, the paper's ``λ(k) ∇J_safe``: the estimate is rolled out from the current state
  through the surrogate ``F_hat``, ``J_safe`` (Eq. 5) is the certificate summed along the rollout (bilinear
  interpolation), and its gradient (Alg. 1, lines 8-10) is the reverse-mode adjoint written out: the
  certificate's bilinear slope at each rolled-out position (``SafetyCertificate.value_and_gradient``)
  carried back through the rollout (:meth:`~dsafe_agents.surrogate.BicycleModel.plan_rollout`, whose start
  is computed once per replan), so a guidance call is one rollout without an autograd graph and a short
  explicit backward pass, both in numpy, where these few hundred numbers cost a fraction of torch's
  per-operation overhead. A certificate or surrogate without those
  methods (a stand-in) is differentiated by autograd through ``value_torch`` and ``rollout``.
* :class:`SmoothnessTerm`, beyond the paper: ``-μ ∇S`` with ``S`` the plan's squared action steps, the
  steps whose norms Eq. 15 averages.
* :class:`PaceTerm`, beyond the paper: while the car is slower than a pace speed, a push of every
  longitudinal command towards more gas, in proportion to the shortfall, so that a copilot that has
  slowed down (its training data never stands still mid-track) pulls away again; the safety term still
  pushes back where moving would leave the safe set. The certified plan selection applies it only to
  the copilot's own plans (ρ = 1), never to a human plan being handed over.

Units. The plan inside the model is normalised (the copilot's action normaliser); ``J_safe`` is a
function of the real actions ``A = unnormalize(x)``, and the gradient is taken with respect to the
normalised ``x^{0|k}``, the space the posterior mean lives in. ``unnormalize`` is taken to be the action
normaliser's per-channel affine map ``(x + 1) / 2 (max - min) + min``: its Jacobian is diagonal, the slope
``unnormalize(1) - unnormalize(0)`` (:func:`affine_slope`). With the raw certificate (world units)
that gradient is large and grows with speed, so by default (``GuidanceConfig.normalize``) each plan's
gradient is divided by its RMS: ``λ0`` is then the RMS size of the guidance step in normalised action
units, independent of speed and horizon. ``normalize=False`` is the literal Eq. 12.

A term whose input or gradient is NaN or infinite adds nothing at that step, and the skip is counted in
:attr:`Guidance.skipped_steps`.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np
import torch

from dsafe_agents.risk import rollout_positions
from dsafe_agents.shipped import shipped_field

SMOOTHNESS_STABILITY = 2.0  # μ times S's largest curvature must stay under this for a stable descent step
SMOOTHNESS_CURVATURE = 10.0  # a bound on S's largest curvature in normalised units (Gershgorin, with margin)
RMS_FLOOR = 1e-8  # the RMS is clamped to this before dividing by it
LONGITUDINAL = 1  # the action channel of the longitudinal command [steer, longitudinal]
FLAT_RMS = 1e-7  # a plan whose gradient RMS is below this has a flat cost: it gets no push


@dataclass(frozen=True)
class GuidanceConfig:
    """The ``guidance`` section of the shared-autonomy config.

    Attributes:
        scale: λ0 of ``λ(k) = λ0 k / K`` (Eq. 12; the paper 0.2), >= 0 and finite; 0 disables the safety term.
            It is applied at every reverse step, so its total push grows with the chain's steps: 0.2 on the
            shipped 10-step chain (``Σ k/K = 5.5``) is about 0.44 on a 4-step one (``Σ k/K = 2.5``).
        normalize: divide each plan's safety gradient by its RMS (module docstring); off is Eq. 12 as written.
        smoothness: μ in ``[0, 0.2)``, beyond the paper: every reverse step also moves the plan by ``-μ ∇S``,
            ``S = Σ_i ||a_{i+1} - a_i||² (+ ||a_0 - a_prev||²`` when the plan continues an executed action``)``
            in real action units. Not scaled by ``k / K``: the last reverse steps are the ones that would
            restore the demonstrations' jerk. Below 0.2 the descent is stable (μ times ``S``'s largest
            curvature, 10, stays under 2). 0 is the paper's Eq. 12 alone.
        pace: ν >= 0, beyond the paper: every reverse step adds ``ν (k / K) max(0, 1 - v / pace_speed)`` to each
            longitudinal command of the plan (normalised units), ``v`` the car's speed now (:class:`PaceTerm`);
            0 disables it (the paper). Rescaled with the chain's steps as ``scale`` is.
        pace_speed: the speed (world units/s, > 0) below which the pace term pushes.
    """

    scale: float = shipped_field("guidance.scale")
    normalize: bool = shipped_field("guidance.normalize")
    smoothness: float = shipped_field("guidance.smoothness")
    pace: float = shipped_field("guidance.pace")
    pace_speed: float = shipped_field("guidance.pace_speed")

    def __post_init__(self) -> None:
        if not 0 <= self.scale < float("inf"):
            raise ValueError(f"guidance.scale (lambda0) must be a finite number >= 0, got {self.scale!r}")
        if not isinstance(self.normalize, bool):
            raise ValueError(f"guidance.normalize must be true or false, got {self.normalize!r}")
        if not 0 <= self.pace < float("inf"):
            raise ValueError(f"guidance.pace must be a finite number >= 0, got {self.pace!r}")
        if not 0 < self.pace_speed < float("inf"):
            raise ValueError(f"guidance.pace_speed must be a finite speed > 0 (world units/s), got {self.pace_speed!r}")
        bound = SMOOTHNESS_STABILITY / SMOOTHNESS_CURVATURE
        if not 0.0 <= self.smoothness < bound:
            raise ValueError(f"guidance.smoothness must be in [0, {bound:g}) (larger is unstable), got "
                             f"{self.smoothness!r}")

    @classmethod
    def paper(cls) -> GuidanceConfig:
        """The paper's guidance: λ0 = 0.2 on the normalised gradient, no smoothness term."""
        return cls(scale=0.2, normalize=True, smoothness=0.0, pace=0.0)

    @classmethod
    def off(cls) -> GuidanceConfig:
        """No guidance at all: the copilot's prior alone (the "w/o guide" row of Table III)."""
        return cls(scale=0.0, normalize=True, smoothness=0.0, pace=0.0)


def guidance_weight(k: int, num_steps: int, scale: float) -> float:
    """``λ(k) = λ0 · k / K`` (Eq. 12): strongest at high noise, zero at ``k = 0``."""
    return scale * k / num_steps


def safety_cost(certificate: Any, dynamics: Any, state: Any, plans: torch.Tensor, prev_action: Any = None,
                hinge: float | None = None) -> torch.Tensor:
    """Eq. 5: ``J_safe(A) = Σ_{i=1}^{t_pred} V(p_{t+i})`` per plan ``(...,)``, differentiable in ``plans``.

    With ``hinge`` = h: ``Σ_i min(V(p_{t+i}) - h, 0)`` (``margin.hinge``, :class:`~dsafe_agents.risk.MarginConfig`).
    """
    v = certificate.value_torch(rollout_positions(dynamics, state, plans, prev_action))
    if hinge is not None:
        v = torch.clamp(v - hinge, max=0.0)
    return v.sum(dim=-1)


def affine_slope(unnormalize: Callable, like: torch.Tensor) -> torch.Tensor:
    """The diagonal Jacobian of a per-element affine ``unnormalize`` (the action normaliser's map), shaped like
    ``like``: ``unnormalize(1) - unnormalize(0)``."""
    return unnormalize(torch.ones_like(like)) - unnormalize(torch.zeros_like(like))


@dataclass(frozen=True)
class PlanEstimate:
    """The Tweedie estimate ``x^{0|k}`` a guidance term is given, in float64 numpy.

    Attributes:
        x: the estimate in normalised action units ``(B, T, 2)``.
        actions: ``unnormalize(x)``, real action units.
        slope: ``d actions / d x``, the affine map's diagonal Jacobian (:func:`affine_slope`), shaped like ``x``.
    """

    x: np.ndarray
    actions: np.ndarray
    slope: np.ndarray


def _has_adjoint(certificate: Any, dynamics: Any) -> bool:
    """Whether the certificate and the surrogate give their gradients without autograd (the library's do)."""
    return hasattr(certificate, "value_and_gradient") and hasattr(dynamics, "plan_rollout")


class SafetyTerm:
    """``λ(k) ∇_{x^{0|k}} J_safe(unnormalize(x^{0|k}))`` of Eq. 12 (Alg. 1, lines 8-10, 13)."""

    def __init__(self, certificate: Any, dynamics: Any, state: torch.Tensor, unnormalize: Callable,
                 num_steps: int, *, scale: float, normalize: bool, prev_action: torch.Tensor | None,
                 hinge: float | None = None) -> None:
        self.certificate, self.dynamics, self.state = certificate, dynamics, state
        self.unnormalize, self.num_steps = unnormalize, int(num_steps)
        self.scale, self.normalize, self.prev_action, self.hinge = scale, normalize, prev_action, hinge
        self.rollout = dynamics.plan_rollout(state, prev_action) if _has_adjoint(certificate, dynamics) else None

    def gradient(self, plan: PlanEstimate) -> np.ndarray:
        """``∇_{x^{0|k}} J_safe`` (Eq. 5) for each plan of the batch: the adjoint of the rollout and the
        certificate (module docstring), or autograd for a certificate or surrogate without one."""
        if self.rollout is None:
            return self._autograd_gradient(plan)
        poses, vjp = self.rollout(plan.actions)
        v, dv = self.certificate.value_and_gradient(poses[..., :2])
        if self.hinge is not None:  # min(V - h, 0) passes V's gradient where V - h <= 0
            dv = np.where((v - self.hinge <= 0.0)[..., None], dv, 0.0)
        return vjp(dv) * plan.slope

    def _autograd_gradient(self, plan: PlanEstimate) -> np.ndarray:
        with torch.enable_grad():
            x = torch.from_numpy(plan.x).float().requires_grad_(True)
            j = safety_cost(self.certificate, self.dynamics, self.state, self.unnormalize(x), self.prev_action,
                            self.hinge)
            (g,) = torch.autograd.grad(j.sum(), x)
        return g.double().numpy()

    def __call__(self, plan: PlanEstimate, k: int) -> np.ndarray | None:
        lam = guidance_weight(k, self.num_steps, self.scale)
        if lam == 0.0:
            return None
        g = self.gradient(plan)
        if not np.isfinite(g).all():
            raise FloatingPointError("non-finite safety gradient")
        if self.normalize:
            rms = np.sqrt(np.mean(g * g, axis=tuple(range(1, g.ndim)), keepdims=True))
            g = np.where(rms > FLAT_RMS, g / np.maximum(rms, RMS_FLOOR), 0.0)
        return lam * g


class SmoothnessTerm:
    """``-μ ∇_x S``, ``S = Σ_i ||a_{i+1} - a_i||² + ||a_0 - a_prev||²`` in real action units (beyond the paper)."""

    def __init__(self, unnormalize: Callable, *, weight: float, continue_from: torch.Tensor | None) -> None:
        self.unnormalize, self.weight, self.continue_from = unnormalize, weight, continue_from
        self._continue_from = None if continue_from is None else np.asarray(continue_from, dtype=np.float64)

    def gradient(self, plan: PlanEstimate) -> np.ndarray:
        """``∇_x S`` for each plan of the batch: with ``d_i = a_i - a_{i-1}`` (``d_0 = a_0 - a_prev``, or 0 for a
        free first action), ``∂S/∂a_i = 2 (d_i - d_{i+1})`` (``d_T = 0``), times the unnormalize slope."""
        a = plan.actions
        d = np.zeros((*a.shape[:-2], a.shape[-2] + 1, a.shape[-1]))  # d_0 .. d_T
        d[..., 1:-1, :] = a[..., 1:, :] - a[..., :-1, :]
        if self._continue_from is not None:
            d[..., 0, :] = a[..., 0, :] - self._continue_from
        return 2 * (d[..., :-1, :] - d[..., 1:, :]) * plan.slope

    def __call__(self, plan: PlanEstimate, k: int) -> np.ndarray | None:
        return -self.weight * self.gradient(plan)


class PaceTerm:
    """``ν (k / K) max(0, 1 - v / v_pace)`` added to every longitudinal command (normalised units; beyond the paper)."""

    def __init__(self, speed: float, num_steps: int, *, weight: float, pace_speed: float) -> None:
        self.push = weight * max(0.0, 1.0 - float(speed) / pace_speed)
        self.num_steps = int(num_steps)

    def __call__(self, plan: PlanEstimate, k: int) -> np.ndarray | None:
        lam = self.push * k / self.num_steps
        if lam == 0.0:
            return None
        step = np.zeros_like(plan.x)
        step[..., LONGITUDINAL] = lam
        return step


Term = Callable[[PlanEstimate, int], "np.ndarray | None"]


class Guidance:
    """The guidance step of Eq. 12 as a sum of terms: a callable ``(x_k, x0_hat, k) -> step`` for the samplers.

    The estimate is handed to the terms once per call as a :class:`PlanEstimate` (numpy, float64; the affine
    ``unnormalize`` reduced to its offset and slope, computed once per plan shape), and their steps are summed
    in numpy: one conversion from and to torch per reverse step.
    """

    def __init__(self, terms: Sequence[Term], unnormalize: Callable) -> None:
        self.terms = list(terms)
        self.unnormalize = unnormalize
        self.skipped_steps = 0
        self.calls = 0
        self._affine: dict[tuple[int, ...], tuple[np.ndarray, np.ndarray]] = {}

    def estimate(self, x0_hat: torch.Tensor) -> PlanEstimate:
        """``x0_hat`` as the :class:`PlanEstimate` the terms take."""
        shape = tuple(x0_hat.shape)
        if shape not in self._affine:
            with torch.no_grad():
                zero = torch.zeros(shape, dtype=torch.float32)
                offset = self.unnormalize(zero)
                self._affine[shape] = (offset.double().numpy(), affine_slope(self.unnormalize, zero).double().numpy())
        offset, slope = self._affine[shape]
        x = x0_hat.detach().cpu().numpy().astype(np.float64)
        return PlanEstimate(x, x * slope + offset, slope)

    def __call__(self, x_k: torch.Tensor, x0_hat: torch.Tensor, k: int) -> torch.Tensor:
        self.calls += 1
        if not self.terms:
            return torch.zeros_like(x_k)
        plan = self.estimate(x0_hat)
        if not np.isfinite(plan.x).all():
            self.skipped_steps += 1
            return torch.zeros_like(x_k)
        total = None
        for term in self.terms:
            try:
                step = term(plan, k)
            except FloatingPointError:
                self.skipped_steps += 1
                continue
            if step is not None:
                total = step if total is None else total + step
        return torch.zeros_like(x_k) if total is None else torch.from_numpy(total).to(x_k.dtype)

    def without(self, kind: type | tuple[type, ...]) -> Guidance:
        """The same guidance without its terms of type ``kind`` (a type or a tuple of types; e.g. the emergency
        level's: no smoothness, no pace)."""
        return Guidance([t for t in self.terms if not isinstance(t, kind)], self.unnormalize)


def make_guidance(
    config: GuidanceConfig, certificate: Any, dynamics: Any, state: Any, unnormalize: Callable, num_steps: int,
    *, prev_action: Any = None, continue_from: Any = None, hinge: float | None = None,
) -> Guidance:
    """The guidance of ``config`` for one replan from ``state``.

    Args:
        config: the guidance section.
        certificate: the map's safety certificate (``value_and_gradient``, else ``value_torch``).
        dynamics: the surrogate ``F_hat`` (``plan_rollout``, else ``rollout``).
        state: the current env state ``[x, y, theta, vx, vy]``.
        unnormalize: maps normalised plans to real actions, per-element affine (the action normaliser's map).
        num_steps: K of the schedule.
        prev_action: the action applied before the plan starts (initial wheel angle of the rollout).
        continue_from: the executed action the plan continues, for the smoothness term's first step
            (None: the plan's first action is free, e.g. at a hard switch).
        hinge: the safety term's hinge ``h`` (``margin.hinge``; None: Eq. 5 as written, :func:`safety_cost`).
    """
    st = torch.as_tensor(state, dtype=torch.float32)
    if st.shape != (5,) or not torch.isfinite(st).all():
        raise ValueError(f"state must be a finite (5,) vector [x, y, theta, vx, vy], got {st.tolist()}")
    prev = None if prev_action is None else torch.as_tensor(prev_action, dtype=torch.float32)
    terms: list = []
    if config.scale > 0:
        terms.append(SafetyTerm(certificate, dynamics, st, unnormalize, num_steps, scale=config.scale,
                                normalize=config.normalize, prev_action=prev, hinge=hinge))
    if config.smoothness > 0:
        cont = None if continue_from is None else torch.as_tensor(continue_from, dtype=torch.float32)
        terms.append(SmoothnessTerm(unnormalize, weight=config.smoothness, continue_from=cont))
    if config.pace > 0:
        terms.append(PaceTerm(float(torch.linalg.norm(st[3:5])), num_steps, weight=config.pace,
                              pace_speed=config.pace_speed))
    return Guidance(terms, unnormalize)
