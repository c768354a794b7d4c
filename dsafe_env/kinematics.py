"""Kinematic bicycle model of the car, written once for numpy and torch.

This is the equation of the kinematic surrogate ``F_hat`` of the paper
(Sec. II-D, II-F): the agents fit its parameters to the simulator and roll
plans through it differentiably (``dsafe_agents.surrogate``), and the map-track
environment (``DSafeMapTrack-v0``) drives its car with it. The same function
serves both: it takes numpy arrays or torch tensors and uses the matching ops.
:func:`bicycle_rollout_vjp` is the rollout's reverse pass written out, the
gradient the safety guidance needs with respect to a plan's actions. On numpy
arrays both run as compiled loops (numba): a decision rolls out a few plans of
15 steps at every reverse step, where numpy's per-call overhead would dominate.

Model state ``q = [x, y, theta, v, delta]``: position, heading of the forward
axis, forward speed (>= 0) and front-wheel angle (positive = left). One step
of ``dt`` under the action ``[a_s, a_v]`` (``a_s = +1`` steers right):

    delta' = delta + k_steer * (clip(-steer_max * a_s, ±steer_limit) - delta)    (first-order steering lag)
    v'     = max(v + dt * (accel * max(a_v, 0) / (1 + accel_falloff * v) - brake * max(-a_v, 0) - drag * v), 0)
    theta' = theta + dt * v' * tan(delta') / (wheelbase * (1 + understeer * v'^2))
    x'     = x + dt * v' * cos(theta'),   y' = y + dt * v' * sin(theta')
"""

from __future__ import annotations

from dataclasses import asdict, dataclass, fields
from typing import Any

import numba
import numpy as np

CONTROL_PERIOD = 0.1  # seconds per env step: every environment here runs at 10 Hz (Sec. II-B)


@dataclass(frozen=True)
class BicycleParams:
    """Parameters of the kinematic bicycle (world units, seconds).

    The defaults are CarRacing's geometry (wheelbase between its axles, its
    0.4 rad wheel-joint limit) with gains roughly matched to its car; the
    agents' ``dsafe fit-dynamics`` identifies better ones from rollouts.
    """

    wheelbase: float = 3.24  # distance between front and rear axle
    steer_max: float = 0.4  # front-wheel angle per unit of a_s (rad), up to steer_limit
    # CarRacing's front-wheel joint limit (rad): its wheels turn to the commanded angle a_s rad, at most 0.4
    steer_limit: float = 0.4
    steer_lag: float = 0.5  # fraction of the steering error closed per step, in (0, 1]
    accel: float = 25.0  # acceleration at full throttle (units / s^2)
    brake: float = 60.0  # deceleration at a_v = -1 (units / s^2)
    drag: float = 0.1  # linear drag (1 / s)
    understeer: float = 0.0  # yaw-rate reduction with speed, (s / unit)^2: tyres slip at speed
    # throttle's acceleration falls with speed, (s / unit): CarRacing's engine is power-limited (its wheel
    # torque goes as gas / (omega + 5)); 0 is a constant acceleration
    accel_falloff: float = 0.0
    dt: float = CONTROL_PERIOD  # step (s): the env's control period

    def __post_init__(self) -> None:
        for f in fields(self):
            v = getattr(self, f.name)
            if not np.isfinite(v):
                raise ValueError(f"BicycleParams.{f.name} must be finite, got {v!r}")
        for name in ("wheelbase", "steer_max", "steer_limit", "dt"):
            if getattr(self, name) <= 0:
                raise ValueError(f"BicycleParams.{name} must be > 0, got {getattr(self, name)!r}")
        if not 0 < self.steer_lag <= 1:
            raise ValueError(f"BicycleParams.steer_lag must be in (0, 1], got {self.steer_lag!r}")
        for name in ("accel", "brake", "drag", "understeer", "accel_falloff"):
            if getattr(self, name) < 0:
                raise ValueError(f"BicycleParams.{name} must be >= 0, got {getattr(self, name)!r}")

    def as_dict(self) -> dict[str, float]:
        return {k: float(v) for k, v in asdict(self).items()}


def _ops(x: Any):
    """(cos, sin, tan, relu, stack) for numpy arrays or torch tensors."""
    if isinstance(x, np.ndarray) or np.isscalar(x):
        return np.cos, np.sin, np.tan, (lambda a: np.maximum(a, 0.0)), (lambda xs: np.stack(xs, axis=-1))
    import torch

    return torch.cos, torch.sin, torch.tan, torch.relu, (lambda xs: torch.stack(xs, dim=-1))


def steering_target(a_s: Any, p: Any) -> Any:
    """The front-wheel angle (rad) the steering command ``a_s`` turns the wheels to: ``-steer_max a_s``, limited to
    ``±steer_limit`` (the module docstring's ``clip``)."""
    target = -p.steer_max * a_s
    if isinstance(target, np.ndarray) or np.isscalar(target):
        return np.clip(target, -p.steer_limit, p.steer_limit)
    return target.clamp(-p.steer_limit, p.steer_limit)


def bicycle_step(q: Any, action: Any, p: Any) -> Any:
    """One step of the kinematic bicycle (module docstring), batched over leading dims.

    ``q``: ``(..., 5)`` model state, ``action``: ``(..., 2)``. ``p`` is a
    :class:`BicycleParams` or any object with the same attributes (floats or
    tensors, e.g. learnable parameters).
    """
    cos, sin, tan, relu, stack = _ops(q)
    x, y, th, v, d = q[..., 0], q[..., 1], q[..., 2], q[..., 3], q[..., 4]
    a_s, a_v = action[..., 0], action[..., 1]
    d = d + p.steer_lag * (steering_target(a_s, p) - d)
    v = relu(v + p.dt * (p.accel * relu(a_v) / (1 + p.accel_falloff * v) - p.brake * relu(-a_v) - p.drag * v))
    th = th + p.dt * v * tan(d) / (p.wheelbase * (1 + p.understeer * v * v))
    x = x + p.dt * v * cos(th)
    y = y + p.dt * v * sin(th)
    return stack([x, y, th, v, d])


def _steering_weights(ar: Any, p: Any) -> Any:
    """``W[k, j]`` of the steering lag unrolled over a plan (``ar`` = ``0 .. T-1``): ``lag * c^(k-j)`` for ``j <= k``.

    ``delta_k = c^(k+1) delta_0 + sum_j W[k, j] target_j`` with ``c = 1 - lag`` and ``target_j`` the
    :func:`steering_target` of ``a_s,j``.
    """
    c = 1 - p.steer_lag
    lags = ar[:, None] - ar[None, :]  # k - j
    return p.steer_lag * (c ** (lags * (lags >= 0))) * (lags >= 0)


def bicycle_rollout(q0: Any, actions: Any, p: Any) -> Any:
    """Roll ``actions`` ``(..., T, 2)`` from ``q0`` ``(..., 5)``: model states ``(..., T, 5)`` of steps 1..T.

    The same model as :func:`bicycle_step` applied ``T`` times. Numpy arrays with float parameters (every
    inference-time rollout: the trigger, the certified plan choice, the guidance at every reverse step) run
    it step by step in one compiled loop (:func:`_rollout_kernel`, numba), plan after plan: on a few plans
    of 15 steps, a fraction of the cost of even a few vectorised numpy calls. Torch tensors (fitting the
    surrogate, autograd) run it vectorised over the plan: the steering lag, a linear recurrence, unrolled as
    a lower-triangular weighting of the commands, heading and position as cumulative sums once the speeds
    and wheel angles are known, and only the speed recurrence stepped in a loop.
    """
    if isinstance(q0, np.ndarray) and isinstance(actions, np.ndarray) and isinstance(p.steer_lag, float):
        q0, actions, shape = _as_plans(q0, actions)
        out = np.empty((*actions.shape[:-1], 5))
        _rollout_kernel(q0, actions, *_kernel_params(p), out)
        return out.reshape(*shape, 5)
    import torch

    cos, sin, tan, relu, stack = _ops(q0)
    ar = torch.arange(actions.shape[-2], dtype=actions.dtype)
    x0, y0, th0, v0, d0 = (q0[..., i] for i in range(5))
    a_s, a_v = actions[..., 0], actions[..., 1]
    c = 1 - p.steer_lag
    d = steering_target(a_s, p) @ _steering_weights(ar, p).T + (c ** (ar + 1)) * d0[..., None]
    gas, brake = p.accel * relu(a_v), p.brake * relu(-a_v)
    speeds, v = [], v0
    for k in range(actions.shape[-2]):
        v = relu(v + p.dt * (gas[..., k] / (1 + p.accel_falloff * v) - brake[..., k] - p.drag * v))
        speeds.append(v)
    v = stack(speeds)
    th = th0[..., None] + torch.cumsum(p.dt * v * tan(d) / (p.wheelbase * (1 + p.understeer * v * v)), dim=-1)
    x = x0[..., None] + torch.cumsum(p.dt * v * cos(th), dim=-1)
    y = y0[..., None] + torch.cumsum(p.dt * v * sin(th), dim=-1)
    return stack([x, y, th, v, d])


def _as_plans(q0: np.ndarray, actions: np.ndarray) -> tuple[np.ndarray, np.ndarray, tuple[int, ...]]:
    """``q0`` and ``actions`` broadcast to one batch shape and flattened to ``(N, 5)`` and ``(N, T, 2)`` C-contiguous
    float64 (the kernels' layout), and the batch shape + ``(T,)`` to restore."""
    batch = np.broadcast_shapes(q0.shape[:-1], actions.shape[:-2])
    t = actions.shape[-2]
    return kernel_array(np.broadcast_to(q0, (*batch, 5)), (-1, 5)), kernel_array(
        np.broadcast_to(actions, (*batch, t, 2)), (-1, t, 2)), (*batch, t)


def kernel_array(a: np.ndarray, shape: tuple[int, ...], dtype: type = np.float64) -> np.ndarray:
    """``a`` as a writeable C-contiguous array of ``dtype`` and ``shape``, copied only where needed: numba compiles a
    kernel once per layout, and a read-only view (a broadcast, a frozen buffer) would be a second one."""
    a = np.ascontiguousarray(a, dtype=dtype).reshape(shape)
    return a if a.flags.writeable else a.copy()


def warm_up_kernels() -> None:
    """Compile the numpy rollout's kernels, or load them from numba's on-disk cache, now: the first call of a process
    pays for it (``docs/performance.md``), and a controller pays it when it is built rather than at its first
    decision."""
    q0, actions = np.zeros((1, 5)), np.zeros((1, 1, 2))
    bicycle_rollout_vjp(q0, actions, BicycleParams(), np.zeros((1, 1, 5)))


def _kernel_params(p: Any) -> tuple[float, ...]:
    """The parameters as the kernels take them (floats, in their argument order)."""
    return tuple(float(getattr(p, name)) for name in ("steer_max", "steer_limit", "steer_lag", "accel", "brake", "drag",
                                                      "understeer", "accel_falloff", "wheelbase", "dt"))


@numba.njit(cache=True)
def _rollout_kernel(q0, actions, steer_max, steer_limit, lag, accel, brake, drag, understeer, falloff, wheelbase, dt,
                    out):  # pragma: no cover  (compiled; tested through bicycle_rollout)
    """:func:`bicycle_step` ``T`` times for each of ``N`` plans: ``q0`` ``(N, 5)``, ``actions`` ``(N, T, 2)`` → ``out``
    ``(N, T, 5)``."""
    for n in range(actions.shape[0]):
        x, y, th, v, d = q0[n, 0], q0[n, 1], q0[n, 2], q0[n, 3], q0[n, 4]
        for k in range(actions.shape[1]):
            a_s, a_v = actions[n, k, 0], actions[n, k, 1]
            d = d + lag * (min(max(-steer_max * a_s, -steer_limit), steer_limit) - d)
            v = max(v + dt * (accel * max(a_v, 0.0) / (1.0 + falloff * v) - brake * max(-a_v, 0.0) - drag * v), 0.0)
            th = th + dt * v * np.tan(d) / (wheelbase * (1.0 + understeer * v * v))
            x = x + dt * v * np.cos(th)
            y = y + dt * v * np.sin(th)
            out[n, k, 0], out[n, k, 1], out[n, k, 2], out[n, k, 3], out[n, k, 4] = x, y, th, v, d


def bicycle_rollout_vjp(q0: Any, actions: Any, p: Any, grad_states: Any, *, states: Any = None) -> Any:
    """The vector-Jacobian product ``grad_states^T d(states) / d(actions)`` of :func:`bicycle_rollout`.

    ``grad_states`` ``(..., T, m)`` is the gradient of a scalar with respect to the first ``m <= 5`` channels
    ``[x, y, theta, v, delta]`` of the rollout's states (e.g. ``m = 2``: positions only); the result is that
    scalar's gradient with respect to ``actions`` ``(..., T, 2)``, the one autograd gives through
    :func:`bicycle_rollout`. The reverse pass of the module docstring's step, run backwards over the plan in one
    compiled loop (:func:`_rollout_vjp_kernel`): the position sums, the heading sum (with understeer), the
    steering lag, and the speed recursion (``max(., 0)`` has slope 0 at its kink, as ``torch.relu``). ``states``,
    if given, is the rollout ``bicycle_rollout(q0, actions, p)`` already computed. The parameters are constants
    (floats). ``q0`` and ``actions`` must have the same batch dims. Torch tensors are taken too, and the result
    is then a tensor of ``actions``' dtype, with no autograd graph.
    """
    if not isinstance(actions, np.ndarray):
        import torch

        as_np = lambda t: None if t is None else t.detach().cpu().numpy()  # noqa: E731
        out = bicycle_rollout_vjp(as_np(q0), as_np(actions), p, as_np(grad_states), states=as_np(states))
        return torch.from_numpy(out).to(actions.dtype)
    if states is None:
        states = bicycle_rollout(q0, actions, p)
    m = grad_states.shape[-1]
    if not 1 <= m <= 5 or grad_states.shape[:-1] != states.shape[:-1]:
        raise ValueError(f"grad_states must have shape {tuple(states.shape[:-1])} + (m,) with 1 <= m <= 5, got "
                         f"{tuple(grad_states.shape)}")
    q0_flat, a_flat, shape = _as_plans(q0, actions)
    grad = np.zeros((*a_flat.shape[:-1], 5))
    grad[..., :m] = grad_states.reshape(*a_flat.shape[:-1], m)
    out = np.empty_like(a_flat)
    _rollout_vjp_kernel(q0_flat, a_flat, kernel_array(states, (-1, shape[-1], 5)), grad, *_kernel_params(p), out)
    return out.reshape(*shape, 2).astype(actions.dtype)


@numba.njit(cache=True)
def _rollout_vjp_kernel(q0, actions, states, grad, steer_max, steer_limit, lag, accel, brake, drag, understeer, falloff,
                        wheelbase, dt, out):  # pragma: no cover  (compiled; tested through bicycle_rollout_vjp)
    """The reverse pass of :func:`_rollout_kernel`: ``grad`` ``(N, T, 5)`` on its states → ``out`` ``(N, T, 2)``.

    Backwards from the last step, the adjoints of ``x, y`` and ``theta`` accumulate (each step adds to them);
    the speed's and the wheel angle's are carried back through their recursions, ``dv_k/dv_{k-1}`` (zero when
    the car stands, ``v_k = 0``) and ``d delta_k / d delta_{k-1} = 1 - lag``.
    """
    for n in range(actions.shape[0]):
        ax = ay = ath = av_next = ad_next = 0.0
        for k in range(actions.shape[1] - 1, -1, -1):
            th, v, d = states[n, k, 2], states[n, k, 3], states[n, k, 4]
            v_prev = states[n, k - 1, 3] if k > 0 else q0[n, 3]
            a_s, a_v = actions[n, k, 0], actions[n, k, 1]
            ax += grad[n, k, 0]
            ay += grad[n, k, 1]
            cos_th, sin_th = np.cos(th), np.sin(th)
            ath += grad[n, k, 2] + dt * v * (ay * cos_th - ax * sin_th)
            tan_d = np.tan(d)
            slip = understeer * v * v
            # w_k = dt v tan(delta) / (L (1 + u v^2)) adds to theta_k
            av = grad[n, k, 3] + av_next + dt * (ax * cos_th + ay * sin_th) + ath * (
                dt / wheelbase) * tan_d * (1.0 - slip) / ((1.0 + slip) * (1.0 + slip))
            ad = grad[n, k, 4] + (1.0 - lag) * ad_next + ath * (dt / wheelbase) * v * (1.0 + tan_d * tan_d) / (
                1.0 + slip)
            # the target's slope is -steer_max inside the wheels' limit, 0 past it
            out[n, k, 0] = -steer_max * lag * ad if abs(steer_max * a_s) <= steer_limit else 0.0
            falloff_prev = 1.0 + falloff * v_prev
            if v > 0.0:
                dz = dt * accel / falloff_prev if a_v > 0.0 else (dt * brake if a_v < 0.0 else 0.0)
                out[n, k, 1] = av * dz
                gas_slope = dt * accel * falloff * max(a_v, 0.0) / (falloff_prev * falloff_prev)
                av_next = av * ((1.0 - dt * drag) - gas_slope)
            else:
                out[n, k, 1] = 0.0
                av_next = 0.0
            ad_next = ad


def model_state(obs_state: Any, delta: Any = 0.0) -> Any:
    """Model state ``[x, y, theta, v, delta]`` from an env state ``[x, y, theta, vx, vy]`` ``(..., 5)``.

    ``v`` is the velocity's component along the heading (clipped at 0, the
    model does not reverse); ``delta`` the current wheel angle if known.
    """
    cos, sin, _, relu, stack = _ops(obs_state)
    x, y, th, vx, vy = (obs_state[..., i] for i in range(5))
    v = relu(vx * cos(th) + vy * sin(th))
    d = x * 0 + delta
    return stack([x, y, th, v, d])
