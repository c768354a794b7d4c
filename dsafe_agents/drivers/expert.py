"""The expert driver that the copilot learns from: pure pursuit on an obstacle-avoiding path, speed from curvature."""

from __future__ import annotations

from dataclasses import asdict, dataclass, field
from typing import Any

import numpy as np

from dsafe_agents.drivers.base import StaticMap
from dsafe_agents.drivers.planning import Plan, PlanConfig, pure_pursuit


@dataclass
class ExpertConfig:
    """The expert's controller.

    Attributes:
        plan: how the path and its speed profile are built (:class:`PlanConfig`).
        lookahead_base: pure-pursuit look-ahead at standstill (world units, > 0).
        lookahead_time: look-ahead grows by this many seconds of travel (s, >= 0).
        steer_gain: multiplies the pure-pursuit wheel angle (> 0).
        speed_gain: throttle per unit/s of speed deficit (> 0).
        brake_gain: brake per unit/s of excess speed (> 0; CarRacing's brakes are strong, so small).
        speed_preview: the speed target is the profile's minimum over this many seconds ahead (s, >= 0).
        turn_throttle: throttle cap at full steering lock, in [0, 1] (rear-wheel drive: full gas in a
            bend spins the car).
        turn_brake: brake cap at full steering lock, in [0, 1].
        slip_limit: slip angle (heading vs velocity) past which the car counts as sliding (rad, > 0).
        slip_throttle: throttle cap while sliding, in [0, 1].
    """

    plan: PlanConfig = field(default_factory=PlanConfig)
    lookahead_base: float = 4.0
    lookahead_time: float = 0.35
    steer_gain: float = 1.0
    speed_gain: float = 0.15
    brake_gain: float = 0.03
    speed_preview: float = 0.5
    turn_throttle: float = 0.3
    turn_brake: float = 0.4
    slip_limit: float = 0.25
    slip_throttle: float = 0.1

    def __post_init__(self) -> None:
        if isinstance(self.plan, dict):
            self.plan = PlanConfig(**self.plan)
        for name in ("lookahead_base", "steer_gain", "speed_gain", "brake_gain", "slip_limit"):
            v = getattr(self, name)
            if not np.isfinite(v) or v <= 0:
                raise ValueError(f"ExpertConfig.{name} must be a positive number, got {v!r}")
        for name in ("lookahead_time", "speed_preview"):
            v = getattr(self, name)
            if not np.isfinite(v) or v < 0:
                raise ValueError(f"ExpertConfig.{name} must be a non-negative number, got {v!r}")
        for name in ("turn_throttle", "turn_brake", "slip_throttle"):
            v = getattr(self, name)
            if not 0 <= v <= 1:
                raise ValueError(f"ExpertConfig.{name} must be in [0, 1], got {v!r}")


def slip_angle(state: np.ndarray) -> float:
    """Angle between the car's heading and its velocity (rad, 0 when not moving)."""
    vx, vy = float(state[3]), float(state[4])
    if vx * vx + vy * vy < 4.0:
        return 0.0
    return float((np.arctan2(vy, vx) - state[2] + np.pi) % (2 * np.pi) - np.pi)


def longitudinal(speed: float, target: float, steer: float, cfg: ExpertConfig, slip: float = 0.0) -> float:
    """Speed loop ``a_v``, with throttle and brake capped in proportion to the steering (no spin, no skid).

    While the car slides (``|slip|`` past ``cfg.slip_limit``) the throttle is
    lifted to ``cfg.slip_throttle``: rear-wheel drive on full gas keeps spinning.
    """
    err = target - speed
    a_v = cfg.speed_gain * err if err > 0 else cfg.brake_gain * err
    lock = min(abs(steer) / 0.4, 1.0)
    if a_v > 0:
        a_v = min(a_v, 1.0 - (1.0 - cfg.turn_throttle) * lock)
        if abs(slip) > cfg.slip_limit:
            a_v = min(a_v, cfg.slip_throttle)
    else:
        a_v = max(a_v, -(1.0 - (1.0 - cfg.turn_brake) * lock))
    return a_v


class ExpertDriver:
    """A smooth, safe driver: pure pursuit on a path that passes obstacles on the roomier side, speed from curvature.

    Uses only the observation's state and the static map (:class:`StaticMap`).
    """

    name = "expert"

    def __init__(self, config: ExpertConfig | None = None, **overrides: Any) -> None:
        self.config = config or ExpertConfig(**overrides)
        self.plan: Plan | None = None

    def params(self) -> dict:
        """The driver's parameters (stored in datasets)."""
        return asdict(self.config)

    def reset(self, env: Any, seed: int | None = None) -> None:
        self.map = StaticMap.from_env(env)
        self.plan = Plan(self.map, self.config.plan)

    def command(self, state: np.ndarray, plan: Plan, lookahead_scale: float = 1.0, speed_scale: float = 1.0):
        """``(a_s, a_v, target point)`` for the state on ``plan``."""
        cfg = self.config
        speed = float(np.hypot(state[3], state[4]))
        i = plan.locate(np.asarray(state[:2], dtype=np.float64))
        # away from the path, aim farther ahead so the car rejoins it at an angle instead of circling
        ld = (cfg.lookahead_base + cfg.lookahead_time * speed) * lookahead_scale + plan.distance
        target = plan.point_ahead(i, ld)
        steer = float(np.clip(cfg.steer_gain * pure_pursuit(state, target), -1.0, 1.0))
        v_t = speed_scale * plan.speed_ahead(i, max(speed * cfg.speed_preview, cfg.plan.spacing))
        return steer, longitudinal(speed, v_t, steer, cfg, slip_angle(state)), target

    def act(self, obs: dict, info: dict | None = None) -> np.ndarray:
        if self.plan is None:
            raise RuntimeError("ExpertDriver.act() before reset(env)")
        steer, a_v, _ = self.command(np.asarray(obs["state"], dtype=np.float64), self.plan)
        return np.clip(np.array([steer, a_v], dtype=np.float32), -1.0, 1.0)
