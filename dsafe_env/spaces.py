"""The action and observation spaces that every env of this package shares.

``DSafeCarRacing-v0`` and ``DSafeMapTrack-v0`` return the same ``Dict(image, state)`` observation
and take the same action, so a policy trained on one loads and runs on the other (Stable-Baselines3,
for one, refuses a model whose saved spaces differ from the env's). The state bounds are finite,
so that Gymnasium's env checker has nothing to warn about, and wider than either env's state ever
reaches: CarRacing's playfield is +-333 world units and its car tops out near 100 units/s; a map
track must lie within :data:`MAP_EXTENT_LIMIT` of the origin (``DSafeMapTrack`` checks it).
"""

from __future__ import annotations

import numpy as np
from gymnasium import spaces

IMAGE_SHAPE = (96, 96, 3)  # the ego-centric patch, rows x columns x RGB
POSITION_BOUND = 10_000.0  # |x|, |y| (world units)
SPEED_BOUND = 10_000.0  # |vx|, |vy| (world units / s)
# [x, y, theta, vx, vy]; theta is wrapped to [-pi, pi)
STATE_BOUND = np.array([POSITION_BOUND, POSITION_BOUND, np.pi, SPEED_BOUND, SPEED_BOUND], dtype=np.float32)
# A map's extent leaves this much room inside POSITION_BOUND: far more than the car moves in the one
# step after which leaving the map ends the episode.
STEP_REACH = 1_000.0
MAP_EXTENT_LIMIT = POSITION_BOUND - STEP_REACH


def action_space() -> spaces.Box:
    """``Box(-1, 1, (2,), float32)``: ``[a_s, a_v]`` (steer, longitudinal)."""
    return spaces.Box(-1.0, 1.0, shape=(2,), dtype=np.float32)


def observation_space() -> spaces.Dict:
    """``Dict(image=Box(0, 255, (96, 96, 3), uint8), state=Box(-STATE_BOUND, STATE_BOUND, (5,), float32))``."""
    return spaces.Dict(
        image=spaces.Box(0, 255, shape=IMAGE_SHAPE, dtype=np.uint8),
        state=spaces.Box(-STATE_BOUND, STATE_BOUND, dtype=np.float32),
    )
