"""A simple centreline-following controller (pure pursuit with a speed loop)."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass
class CenterlineDriver:
    """Pure pursuit on the track's centreline; ignores obstacles.

    Args:
        lookahead: distance ahead of the car of the pursued point (world units).
        target_speed: speed the longitudinal loop holds (world units / s).
        steer_gain: steering command per radian of heading error.
        speed_gain: longitudinal command per unit of speed error.
    """

    lookahead: float = 12.0
    target_speed: float = 30.0
    steer_gain: float = 1.0
    speed_gain: float = 0.1

    def __post_init__(self) -> None:
        self._centerline = np.zeros((0, 2))

    def reset(self, env, seed: int | None = None) -> None:
        """Read the static map of the (possibly wrapped) env after its reset."""
        self._centerline = np.asarray(env.unwrapped.track_centerline, dtype=np.float64)

    def act(self, obs: dict, info: dict | None = None) -> np.ndarray:
        x, y, theta, vx, vy = (float(v) for v in obs["state"])
        c = self._centerline
        if len(c) == 0:
            raise RuntimeError("CenterlineDriver.act() before reset(env)")
        i = int(np.argmin(np.sum((c - [x, y]) ** 2, axis=1)))
        step = np.linalg.norm(c[(i + 1) % len(c)] - c[i]) or 1.0
        target = c[(i + int(np.ceil(self.lookahead / step))) % len(c)]
        bearing = np.arctan2(target[1] - y, target[0] - x) - theta
        bearing = (bearing + np.pi) % (2 * np.pi) - np.pi
        steer = -self.steer_gain * bearing  # +1 steers right (clockwise)
        speed = np.hypot(vx, vy)
        lon = self.speed_gain * (self.target_speed - speed)
        return np.clip(np.array([steer, lon], dtype=np.float32), -1.0, 1.0)
