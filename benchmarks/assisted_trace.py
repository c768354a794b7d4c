"""One assisted drive, step by step: the phase, the trigger's score, the distance to the edge, the speed, and the
human's command beside the executed one (the shipped models and configuration, or ``--set`` overrides).

Usage: ``python benchmarks/assisted_trace.py DRIVER SEED [--steps 400] [--every 5] [--set NAME=VALUE ...]``
"""

from __future__ import annotations

import argparse
import os

os.environ.setdefault("SDL_VIDEODRIVER", "dummy")

import gymnasium as gym  # noqa: E402
import numpy as np  # noqa: E402
import torch  # noqa: E402

import dsafe_env  # noqa: E402,F401
from dsafe_agents import SharedAutonomyConfig, SharedAutonomyWrapper  # noqa: E402
from dsafe_agents.configuration import parse_assignments  # noqa: E402
from dsafe_agents.drivers import make_driver  # noqa: E402


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("driver", help="a driver spec, e.g. expert or human:average")
    parser.add_argument("seed", type=int, help="track seed")
    parser.add_argument("--steps", type=int, default=400, help="steps of the drive")
    parser.add_argument("--every", type=int, default=5, help="print every this many steps while assisting")
    parser.add_argument("--set", action="append", default=[], metavar="NAME=VALUE", dest="overrides",
                        help="override a SharedAutonomyConfig field by its dotted name (repeatable)")
    args = parser.parse_args()
    torch.set_num_threads(1)
    try:
        config = SharedAutonomyConfig().override(parse_assignments(args.overrides))
        driver = make_driver(args.driver)
    except ValueError as e:
        parser.error(str(e))
    env = SharedAutonomyWrapper(gym.make("DSafeCarRacing-v0", max_episode_steps=args.steps), config=config)
    obs, info = env.reset(seed=args.seed)
    driver.reset(env, seed=args.seed)
    print("| step | phase | score | edge distance | speed | human | executed |")
    print("|---|---|---|---|---|---|---|")
    for t in range(args.steps):
        obs, _, term, trunc, info = env.step(driver.act(obs, info))
        a = info["assist"]
        if a["active"] and t % args.every == 0 or a["triggered"]:
            print(f"| {t} | {a['phase']} | {a['risk']:.2f} | {info['sdf']:.2f} | {info['speed']:.1f} | "
                  f"{np.round(info['human_action'], 2).tolist()} | {np.round(info['executed_action'], 2).tolist()} |")
        if term or trunc:
            break
    env.close()


if __name__ == "__main__":
    main()
