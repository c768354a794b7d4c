"""Kinematic bicycle model of the car, written once for numpy and torch.

This is the equation of the kinematic surrogate ``F_hat`` of the paper
(Sec. II-D, II-F): the agents fit its parameters to the simulator and roll
plans through it differentiably (``dsafe_agents.surrogate``), and the map-track
environment (``DSafeMapTrack-v0``) drives its car with it. The same function
serves both: it takes numpy arrays or torch tensors and uses the matching ops.
:func:`bicycle_rollout_vjp` is the rollout's reverse pass written out (numpy),
the gradient the safety guidance needs with respect to a plan's actions.

Model state ``q = [x, y, theta, v, delta]``: position, heading of the forward
axis, forward speed (>= 0) and front-wheel angle (positive = left). One step
of ``dt`` under the action ``[a_s, a_v]`` (``a_s = +1`` steers right):

    delta' = delta + k_steer * (clip(-steer_max * a_s, ±steer_limit) - delta)    (first-order steering lag)
    v'     = max(v + dt * (accel * max(a_v, 0) / (1 + accel_falloff * v) - brake * max(-a_v, 0) - drag * v), 0)
    theta' = theta + dt * v' * tan(delta') / (wheelbase * (1 + understeer * v'^2))
    x'     = x + dt * v' * cos(theta'),   y' = y + dt * v' * sin(theta')
"""

from __future__ import annotations

import functools
from dataclasses import asdict, dataclass, fields
from types import SimpleNamespace
from typing import Any

import numpy as np

CONTROL_PERIOD = 0.1  # seconds per env step: every environment here runs at 10 Hz (Sec. II-B)
# Up to this many plans per call, the speed recursion (the one loop over a plan's steps) runs on Python floats:
# on the guidance's 8 plans of 15 steps about 3x faster than numpy's per-column calls, at 64 plans 2x slower.
FLOAT_LOOP_MAX_PLANS = 32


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

    The same model as :func:`bicycle_step` applied ``T`` times, with only the speed recurrence (the one
    nonlinear in the state) stepped in a loop: the steering lag is a linear recurrence, unrolled as a
    lower-triangular weighting of the commands, and heading and position are cumulative sums once the
    speeds and wheel angles are known. Guidance differentiates this rollout at every reverse step, so it is
    written as a few vectorised operations over the plan rather than a loop of small ones.
    """
    cos, sin, tan, relu, stack = _ops(q0)
    if isinstance(q0, np.ndarray):
        cumsum, ar = (lambda a: np.cumsum(a, axis=-1)), np.arange(actions.shape[-2], dtype=np.float64)
    else:
        import torch

        cumsum, ar = (lambda a: torch.cumsum(a, dim=-1)), torch.arange(actions.shape[-2], dtype=actions.dtype)
    x0, y0, th0, v0, d0 = (q0[..., i] for i in range(5))
    a_s, a_v = actions[..., 0], actions[..., 1]
    c = 1 - p.steer_lag
    frozen = isinstance(actions, np.ndarray) and isinstance(p.steer_lag, float)
    weights = _frozen_steering_weights(actions.shape[-2], p.steer_lag) if frozen else _steering_weights(ar, p)
    d = steering_target(a_s, p) @ weights.T + (c ** (ar + 1)) * d0[..., None]
    gas, brake = p.accel * relu(a_v), p.brake * relu(-a_v)
    if isinstance(gas, np.ndarray) and gas[..., 0].size <= FLOAT_LOOP_MAX_PLANS:
        v = _speeds_on_floats(v0, gas, brake, p)
    else:
        speeds, v = [], v0
        for k in range(actions.shape[-2]):
            v = relu(v + p.dt * (gas[..., k] / (1 + p.accel_falloff * v) - brake[..., k] - p.drag * v))
            speeds.append(v)
        v = stack(speeds)
    th = th0[..., None] + cumsum(p.dt * v * tan(d) / (p.wheelbase * (1 + p.understeer * v * v)))
    x = x0[..., None] + cumsum(p.dt * v * cos(th))
    y = y0[..., None] + cumsum(p.dt * v * sin(th))
    return stack([x, y, th, v, d])


def _speeds_on_floats(v0: np.ndarray, gas: np.ndarray, brake: np.ndarray, p: Any) -> np.ndarray:
    """The speed recursion of :func:`bicycle_rollout` on Python floats, plan by plan: the same float64 operations in
    the same order (so the same numbers), without numpy's per-call overhead on a few plans' columns."""
    dt, falloff, drag = float(p.dt), float(p.accel_falloff), float(p.drag)
    rows = []
    for v, gas_row, brake_row in zip(np.broadcast_to(v0, gas.shape[:-1]).ravel().tolist(),
                                     gas.reshape(-1, gas.shape[-1]).tolist(), brake.reshape(-1, gas.shape[-1]).tolist(),
                                     strict=True):
        row = []
        for g, b in zip(gas_row, brake_row, strict=True):
            v = max(v + dt * (g / (1 + falloff * v) - b - drag * v), 0.0)
            row.append(v)
        rows.append(row)
    return np.array(rows, dtype=np.float64).reshape(gas.shape)


def _reverse_cumsum(a: np.ndarray, axis: int = -1) -> np.ndarray:
    """``out_i = sum_{k >= i} a_k`` along ``axis``: the adjoint of a cumulative sum."""
    return np.flip(np.cumsum(np.flip(a, axis), axis), axis)


@functools.lru_cache(maxsize=16)
def _frozen_steering_weights(n: int, steer_lag: float) -> np.ndarray:
    """:func:`_steering_weights` of a plan of ``n`` steps for a fixed steering lag, computed once."""
    return _steering_weights(np.arange(n, dtype=np.float64), SimpleNamespace(steer_lag=steer_lag))


def bicycle_rollout_vjp(q0: Any, actions: Any, p: Any, grad_states: Any, *, states: Any = None) -> Any:
    """The vector-Jacobian product ``grad_states^T d(states) / d(actions)`` of :func:`bicycle_rollout`.

    ``grad_states`` ``(..., T, m)`` is the gradient of a scalar with respect to the first ``m <= 5`` channels
    ``[x, y, theta, v, delta]`` of the rollout's states (e.g. ``m = 2``: positions only); the result is that
    scalar's gradient with respect to ``actions`` ``(..., T, 2)``, the one autograd gives through
    :func:`bicycle_rollout`. The reverse pass of the module docstring's equation: the position sums, the heading
    sum (with understeer), the steering lag's weights, and the speed recursion (``max(., 0)`` has slope 0 at its
    kink, as ``torch.relu``). ``states``, if given, is the rollout ``bicycle_rollout(q0, actions, p)`` already
    computed. The parameters are constants (floats). ``q0`` and ``actions`` must have the same batch dims.

    Computed in numpy, where the guidance's small arrays (a few plans of 15 steps) cost a quarter of the time
    of the same operations in torch (``benchmarks/guidance_gradient.py``). Torch tensors are taken too, and
    the result is then a tensor of ``actions``' dtype, with no autograd graph.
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
    grad = np.zeros(states.shape, dtype=states.dtype)
    grad[..., :m] = grad_states
    th, v, d = states[..., 2], states[..., 3], states[..., 4]
    # x_k = x0 + sum_{i<=k} dt v_i cos(theta_i): summand i receives the gradients of every x_k with k >= i
    ex, ey = np.moveaxis(p.dt * _reverse_cumsum(grad[..., :2], axis=-2), -1, 0)
    cos_th, sin_th = np.cos(th), np.sin(th)
    gth = grad[..., 2] + v * (ey * cos_th - ex * sin_th)
    gv = grad[..., 3] + ex * cos_th + ey * sin_th
    # theta_k = theta0 + sum_{i<=k} w_i, w = dt v tan(delta) / (L (1 + u v^2))
    ew = (p.dt / p.wheelbase) * _reverse_cumsum(gth)
    tan_d = np.tan(d)
    slip = p.understeer * v * v
    understeer = 1 + slip
    gd = grad[..., 4] + ew * v * (1 + tan_d * tan_d) / understeer
    gv = gv + ew * tan_d * (1 - slip) / (understeer * understeer)
    # delta = steering_target(a_s) @ W^T + ...: the target's slope is -steer_max inside the limit, 0 past it
    weights = _frozen_steering_weights(actions.shape[-2], float(p.steer_lag))
    turning = np.abs(p.steer_max * actions[..., 0]) <= p.steer_limit  # past the limit the wheels stay put
    g_steer = np.where(turning, (-p.steer_max) * (gd @ weights), 0.0)
    g_speed = _speed_recursion_vjp(q0[..., 3], actions[..., 1], v, gv, p)
    return np.stack([g_steer, g_speed], axis=-1).astype(actions.dtype)


def _speed_recursion_vjp(v0: np.ndarray, a_v: np.ndarray, v: np.ndarray, gv: np.ndarray, p: Any) -> np.ndarray:
    """Gradient w.r.t. ``a_v`` ``(..., T)`` of the speed recursion, given the gradient ``gv`` on its speeds ``v``.

    ``v_k = max(z_k, 0)``, ``z_k = v_{k-1} + dt (accel max(a_v, 0) / (1 + f v_{k-1}) - brake max(-a_v, 0) - drag
    v_{k-1})``. With ``r_k = [v_k > 0] dz_k/dv_{k-1}``, the total gradient on ``v_k`` is
    ``G_k = gv_k + r_{k+1} G_{k+1}``, run backwards from ``G_T = gv_T``; ``z_k`` receives ``[v_k > 0] G_k``.
    """
    falloff = 1 + p.accel_falloff * np.concatenate([v0[..., None], v[..., :-1]], axis=-1)  # 1 + f v_{k-1}
    moving = v > 0
    gas_slope = (p.dt * p.accel * p.accel_falloff) * np.maximum(a_v, 0.0) / (falloff * falloff)
    slope = np.where(moving, (1 - p.dt * p.drag) - gas_slope, 0.0)
    total = _carried_back(gv, slope)
    dz_dav = np.where(a_v > 0, (p.dt * p.accel) / falloff, np.where(a_v < 0, p.dt * p.brake, 0.0))
    return np.where(moving, total * dz_dav, 0.0)


def _carried_back(gv: np.ndarray, slope: np.ndarray) -> np.ndarray:
    """``G_k = gv_k + slope_{k+1} G_{k+1}`` run backwards from ``G_T = gv_T`` (:func:`_speed_recursion_vjp`): on Python
    floats plan by plan for a few plans (as :func:`_speeds_on_floats`), else on numpy columns."""
    if gv[..., 0].size <= FLOAT_LOOP_MAX_PLANS:
        rows = []
        for gv_row, slope_row in zip(gv.reshape(-1, gv.shape[-1]).tolist(), slope.reshape(-1, gv.shape[-1]).tolist(),
                                     strict=True):
            row, carried = [0.0] * len(gv_row), 0.0
            for k in range(len(gv_row) - 1, -1, -1):
                row[k] = gv_row[k] + carried
                carried = slope_row[k] * row[k]
            rows.append(row)
        return np.array(rows, dtype=np.float64).reshape(gv.shape)
    total = np.empty_like(gv)
    carried = np.zeros_like(gv[..., 0])
    for k in range(gv.shape[-1] - 1, -1, -1):
        total[..., k] = gv[..., k] + carried
        carried = slope[..., k] * total[..., k]
    return total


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
