"""Drive one episode with a driver and record it (the loop shared by ``dsafe collect``, the benchmark and play).

Row ``t`` of a recording is ``(obs_t, info_t, a_t)``: the observation the
driver saw, the info returned with it (``reset``'s for ``t = 0``) and the
action it then took. ``T`` rows for ``T`` actions; the observation after the
last action is not a row. The episode summary counts every step's info,
including the last.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from dsafe_agents.drivers.base import check_action, driver_name


@dataclass
class Episode:
    """One recorded episode (arrays are time-first) and its outcome.

    Attributes:
        seed: the env reset seed.
        driver: the driver's name.
        steps: number of actions taken.
        collision_steps: steps during which the car touched an obstacle.
        off_road_steps: steps that ended with the car's centre off the road.
        lap_complete: the lap was finished.
        progress: fraction of track tiles visited.
        mean_speed: mean speed over the steps (units/s).
        min_sdf: the lowest certificate value ``V`` at the car over the steps (its closest call).
        data: ``image``, ``state``, ``action``, ``sdf``, ``on_road``, ``collision`` (empty if not recorded).
    """

    seed: int
    driver: str
    steps: int = 0
    collision_steps: int = 0
    off_road_steps: int = 0
    lap_complete: bool = False
    progress: float = 0.0
    mean_speed: float = 0.0
    min_sdf: float = float("inf")
    data: dict[str, np.ndarray] = field(default_factory=dict)

    @property
    def safe(self) -> bool:
        """No collision and no off-road step."""
        return self.collision_steps == 0 and self.off_road_steps == 0

    @property
    def clean_lap(self) -> bool:
        """A completed lap with no collision and no off-road step."""
        return self.safe and self.lap_complete

    @property
    def lap_time(self) -> float:
        """Seconds driven (0.1 s per step)."""
        return self.steps * 0.1


def run_episode(
    env: Any,
    driver: Any,
    seed: int,
    record: bool = False,
    max_steps: int | None = None,
    stop: Callable[[], bool] | None = None,
    options: dict | None = None,
) -> Episode:
    """Reset ``env`` with ``seed``, drive it with ``driver`` until the episode ends, return the :class:`Episode`.

    ``max_steps`` ends it early; so does ``stop()`` returning true (checked after every step,
    e.g. a person pressing Escape). ``options`` are the env's reset options (e.g. ``{"start_pose": [x, y, theta]}``).

    Raises:
        ValueError: the driver returned a NaN or mis-shaped action (names the driver and the step).
    """
    obs, info = env.reset(seed=int(seed), options=options)
    driver.reset(env, seed=int(seed))
    ep = Episode(seed=int(seed), driver=driver_name(driver))
    rows: dict[str, list] = {k: [] for k in ("image", "state", "action", "sdf", "on_road", "collision")}
    speed = 0.0
    done = False
    while not done:
        action = check_action(driver.act(obs, info), driver, ep.steps)
        if record:
            rows["image"].append(obs["image"])
            rows["state"].append(obs["state"])
            rows["action"].append(action)
            rows["sdf"].append(info["sdf"])
            rows["on_road"].append(info["on_road"])
            rows["collision"].append(info["collision"])
        obs, _reward, terminated, truncated, info = env.step(action)
        ep.steps += 1
        ep.collision_steps += bool(info["collision"])
        ep.off_road_steps += bool(info["off_road"])
        speed += float(info["speed"])
        ep.min_sdf = min(ep.min_sdf, float(info["sdf"]))
        done = terminated or truncated or (max_steps is not None and ep.steps >= max_steps)
        done = done or (stop is not None and bool(stop()))
    ep.lap_complete = bool(info["lap_complete"])
    ep.progress = float(info["progress"])
    ep.mean_speed = speed / max(ep.steps, 1)
    if record:
        ep.data = {
            "image": np.asarray(rows["image"], dtype=np.uint8).reshape(-1, 96, 96, 3),
            "state": np.asarray(rows["state"], dtype=np.float32).reshape(-1, 5),
            "action": np.asarray(rows["action"], dtype=np.float32).reshape(-1, 2),
            "sdf": np.asarray(rows["sdf"], dtype=np.float32),
            "on_road": np.asarray(rows["on_road"], dtype=bool),
            "collision": np.asarray(rows["collision"], dtype=bool),
        }
    return ep
