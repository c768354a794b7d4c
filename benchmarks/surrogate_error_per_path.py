"""How the surrogate's position error grows with the path it predicts over: the basis of ``margin_per_unit``.

Drives each driver on a few track seeds, rolls the shipped ``F_hat`` out over every recorded window of
``--horizon`` steps, and prints the quantiles of position error / path length (both in world units) at
several steps of the window.

Usage: ``python benchmarks/surrogate_error_per_path.py [--seeds 2] [--steps 300] [--horizon 15]``
"""

from __future__ import annotations

import argparse
import os

os.environ.setdefault("SDL_VIDEODRIVER", "dummy")

import gymnasium as gym  # noqa: E402
import numpy as np  # noqa: E402

import dsafe_env  # noqa: E402,F401
from dsafe_agents.data.rollout import run_episode  # noqa: E402
from dsafe_agents.drivers import make_driver  # noqa: E402
from dsafe_agents.surrogate import BicycleModel, pose_errors, window_starts  # noqa: E402

DRIVERS = "expert,human:careful,human:average,human:novice,human:distracted"


def record(specs: list[str], seeds: range, steps: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """States ``(T, 5)``, commands ``(T, 2)`` and episode ends of unassisted drives."""
    env = gym.make("DSafeCarRacing-v0", max_episode_steps=steps)
    episodes = [run_episode(env, make_driver(spec), seed, record=True) for spec in specs for seed in seeds]
    env.close()
    ends = np.cumsum([ep.steps for ep in episodes])
    return (np.concatenate([ep.data["state"] for ep in episodes]).astype(np.float64),
            np.concatenate([ep.data["action"] for ep in episodes]).astype(np.float64), ends)


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--drivers", default=DRIVERS, help="comma-separated driver specs")
    p.add_argument("--seeds", type=int, default=2, help="track seeds per driver, from --seed")
    p.add_argument("--seed", type=int, default=60000, help="first track seed (development seeds)")
    p.add_argument("--steps", type=int, default=300, help="steps per drive")
    p.add_argument("--horizon", type=int, default=15, help="steps of each rolled-out window")
    args = p.parse_args()
    states, actions, ends = record(args.drivers.split(","), range(args.seed, args.seed + args.seeds), args.steps)
    starts = window_starts(ends, args.horizon)
    err, _ = pose_errors(BicycleModel.default(), states, actions, starts, args.horizon)
    idx = starts[:, None] + np.arange(args.horizon)[None, :]
    track = np.concatenate([states[starts][:, None, :2], states[idx + 1][..., :2]], axis=1)
    path = np.linalg.norm(np.diff(track, axis=1), axis=-1).cumsum(axis=1)
    print(f"{len(starts)} windows of {args.horizon} steps")
    print("| step | error / path, median | 90th percentile | 99th percentile | error (units), 90th percentile |")
    print("|---|---|---|---|---|")
    for k in sorted({2, 5, 10, args.horizon - 1}):
        moving = path[:, k] > 1.0
        ratio = err[moving, k] / path[moving, k]
        q = np.quantile(ratio, [0.5, 0.9, 0.99])
        print(f"| {k + 1} | {q[0]:.3f} | {q[1]:.3f} | {q[2]:.3f} | {np.quantile(err[:, k], 0.9):.2f} |")


if __name__ == "__main__":
    main()
