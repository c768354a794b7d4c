"""How close the driver alone comes to the edge after each false takeover of a finished ``dsafe benchmark`` run.

A false takeover is a takeover on a drive whose driver, alone on the same seed, never fails. For each, the
drive is replayed alone (the same driver and seed: drives are deterministic) and the smallest signed
distance to the edge (``info["sdf"]``, world units) within ``--window`` steps from the first takeover step
is printed, with its step and the speed there. A distance below the trigger's margin for ``F_hat``'s error
(``trigger.recovery.margin``) is a near miss that the check cannot tell from a failure. With ``--all-safe``,
every drive whose driver never fails alone is replayed whole, and the safe drives that come within each of
``THRESHOLDS`` of the edge are counted beside those of them that saw a takeover.

Usage: ``python benchmarks/false_takeover_margins.py RUN [--window 30] [--max-steps 400] [--all-safe]``
(``RUN``: a ``dsafe benchmark --out`` folder of whole drives, or its ``drives.json``)
"""

from __future__ import annotations

import argparse
import json
import os
from pathlib import Path

os.environ.setdefault("SDL_VIDEODRIVER", "dummy")

import gymnasium as gym  # noqa: E402
import numpy as np  # noqa: E402

import dsafe_env  # noqa: E402,F401
from dsafe_agents.drivers import make_driver  # noqa: E402

THRESHOLDS = (0.25, 0.5, 1.0, 1.5, 2.0)  # world units from the edge


def closest_approach(driver: str, seed: int, *, start: int, window: int, max_steps: int) -> tuple[float, int, float]:
    """``(distance, step, speed)`` of the driver's closest approach to the edge, alone, in steps
    ``[start, start + window)``."""
    env = gym.make("DSafeCarRacing-v0", max_episode_steps=max_steps)
    obs, info = env.reset(seed=seed)
    human = make_driver(driver)
    human.reset(env, seed=seed)
    best = (np.inf, start, 0.0)
    for t in range(min(max_steps, start + window)):
        obs, _, term, trunc, info = env.step(human.act(obs, info))
        if t >= start and info["sdf"] < best[0]:
            best = (float(info["sdf"]), t, float(info["speed"]))
        if term or trunc:
            break
    env.close()
    return best


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("run", type=Path, help="a `dsafe benchmark --out` folder of whole drives (or its drives.json)")
    p.add_argument("--window", type=int, default=30, help="steps from the first takeover to search (10 Hz)")
    p.add_argument("--max-steps", type=int, default=400, help="the run's steps per drive (`dsafe benchmark`: 400)")
    p.add_argument("--all-safe", action="store_true", help="also replay every safe drive whole and count near misses")
    a = p.parse_args()
    path = a.run / "drives.json" if a.run.is_dir() else a.run
    if not path.is_file():
        p.error(f"no drives.json at {path}: pass a `dsafe benchmark --out` folder of whole drives")
    for flag, value in (("--window", a.window), ("--max-steps", a.max_steps)):
        if value < 1:
            p.error(f"{flag} must be at least 1 step, got {value}")
    drives = [d for d in json.loads(path.read_text()) if d["false_takeover"]]
    print(f"{len(drives)} false takeovers in {path}")
    for d in drives:
        dist, step, speed = closest_approach(d["driver"], d["seed"], start=d["first_takeover"], window=a.window,
                                             max_steps=a.max_steps)
        print(f"{d['driver']:18s} seed {d['seed']}: takeover at step {d['first_takeover']}; alone, closest to the "
              f"edge {dist:.2f} units at step {step} ({speed:.0f} units/s)")
    if a.all_safe:
        safe = [d for d in json.loads(path.read_text()) if not d["needed"]]
        closest = np.array([closest_approach(d["driver"], d["seed"], start=0, window=a.max_steps,
                                             max_steps=a.max_steps)[0] for d in safe])
        taken = np.array([bool(d["false_takeover"]) for d in safe])
        print(f"{len(safe)} safe drives, replayed whole:")
        for th in THRESHOLDS:
            near = closest < th
            print(f"  within {th:.2f} units of the edge: {near.sum()}, of which taken over {(near & taken).sum()}")


if __name__ == "__main__":
    main()
