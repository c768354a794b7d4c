"""Kinematic bicycle model of the car, written once for numpy and torch.

This is the equation of the kinematic surrogate ``F_hat`` of the paper
(Sec. II-D, II-F): the agents fit its parameters to the simulator and roll
plans through it differentiably (``dsafe_agents.surrogate``), and the map-track
environment (``DSafeMapTrack-v0``) drives its car with it. The same function
serves both: it takes numpy arrays or torch tensors and uses the matching ops.

Model state ``q = [x, y, theta, v, delta]``: position, heading of the forward
axis, forward speed (>= 0) and front-wheel angle (positive = left). One step
of ``dt`` under the action ``[a_s, a_v]`` (``a_s = +1`` steers right):

    delta' = delta + k_steer * (-steer_max * a_s - delta)          (first-order steering lag)
    v'     = max(v + dt * (accel * max(a_v, 0) / (1 + accel_falloff * v) - brake * max(-a_v, 0) - drag * v), 0)
    theta' = theta + dt * v' * tan(delta') / (wheelbase * (1 + understeer * v'^2))
    x'     = x + dt * v' * cos(theta'),   y' = y + dt * v' * sin(theta')
"""

from __future__ import annotations

from dataclasses import asdict, dataclass, fields
from typing import Any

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
    steer_max: float = 0.4  # front-wheel angle at |a_s| = 1 (rad)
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
        for name in ("wheelbase", "steer_max", "dt"):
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


def bicycle_step(q: Any, action: Any, p: Any) -> Any:
    """One step of the kinematic bicycle (module docstring), batched over leading dims.

    ``q``: ``(..., 5)`` model state, ``action``: ``(..., 2)``. ``p`` is a
    :class:`BicycleParams` or any object with the same attributes (floats or
    tensors, e.g. learnable parameters).
    """
    cos, sin, tan, relu, stack = _ops(q)
    x, y, th, v, d = q[..., 0], q[..., 1], q[..., 2], q[..., 3], q[..., 4]
    a_s, a_v = action[..., 0], action[..., 1]
    d = d + p.steer_lag * (-p.steer_max * a_s - d)
    v = relu(v + p.dt * (p.accel * relu(a_v) / (1 + p.accel_falloff * v) - p.brake * relu(-a_v) - p.drag * v))
    th = th + p.dt * v * tan(d) / (p.wheelbase * (1 + p.understeer * v * v))
    x = x + p.dt * v * cos(th)
    y = y + p.dt * v * sin(th)
    return stack([x, y, th, v, d])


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
    # steering lag: delta_k = c^k delta_0 + lag * sum_{j<=k} c^(k-j) target_j, with c = 1 - lag
    c = 1 - p.steer_lag
    lags = ar[:, None] - ar[None, :]  # k - j
    weights = p.steer_lag * (c ** (lags * (lags >= 0))) * (lags >= 0)
    d = (-p.steer_max * a_s) @ weights.T + (c ** (ar + 1)) * d0[..., None]
    gas, brake = p.accel * relu(a_v), p.brake * relu(-a_v)
    speeds, v = [], v0
    for k in range(actions.shape[-2]):
        v = relu(v + p.dt * (gas[..., k] / (1 + p.accel_falloff * v) - brake[..., k] - p.drag * v))
        speeds.append(v)
    v = stack(speeds)
    th = th0[..., None] + cumsum(p.dt * v * tan(d) / (p.wheelbase * (1 + p.understeer * v * v)))
    x = x0[..., None] + cumsum(p.dt * v * cos(th))
    y = y0[..., None] + cumsum(p.dt * v * sin(th))
    return stack([x, y, th, v, d])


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
