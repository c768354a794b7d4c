"""Profile the expert and every human preset over many seeds: clean laps, collisions, off-road episodes, lap time.

    .venv/bin/python benchmarks/drivers.py              # 50 seeds (0..49), every driver
    .venv/bin/python benchmarks/drivers.py --episodes 10 --drivers expert,human:distracted
    .venv/bin/python benchmarks/drivers.py --episodes 3 --max-steps 300 --action-steps --drivers expert,expert:styled

A *clean lap* is a completed lap with no collision step and no off-road step;
*collision ep* / *off-road ep* the share of episodes with at least one such
step; *lap time* the mean over completed laps; *min V* the median over
episodes of the episode's lowest certificate value at the car (its closest call,
world units). *steps/s* includes the driver and depends on the machine's load. With ``--action-steps``
two more columns: the mean absolute change of the steering and of the longitudinal command from one step
to the next (what Eq. 15's jerk sums; the episodes are then recorded, which costs memory).
The figures go into docs/results.md ("Drivers").
"""

from __future__ import annotations

import argparse
import time

import numpy as np


def main(argv: list[str] | None = None) -> int:
    import gymnasium as gym
    from tqdm import tqdm

    import dsafe_env  # noqa: F401
    from dsafe_agents.commands._common import driver_list
    from dsafe_agents.data.rollout import run_episode
    from dsafe_agents.drivers import PRESETS, make_driver

    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--episodes", type=int, default=50, help="track seeds per driver")
    p.add_argument("--seed", type=int, default=0, help="first track seed")
    p.add_argument("--drivers", type=driver_list, default=("expert", *(f"human:{k}" for k in PRESETS)),
                   metavar="SPEC[,SPEC...]", help="comma-separated drivers")
    p.add_argument("--max-steps", type=int, default=None, help="end each episode after this many steps")
    p.add_argument("--action-steps", action="store_true", help="also the mean |step| of steering and longitudinal")
    args = p.parse_args(argv)
    if args.max_steps is not None and args.max_steps < 2:
        p.error(f"--max-steps must be >= 2, got {args.max_steps}")
    seeds = range(args.seed, args.seed + args.episodes)
    env = gym.make("DSafeCarRacing-v0")
    print(f"DSafeCarRacing-v0 default kwargs, seeds {seeds.start}..{seeds.stop - 1} "
          f"({args.episodes} episodes per driver)")
    header = (f"{'driver':<28} {'clean lap':>9} {'lap done':>8} {'collision ep':>12} {'off-road ep':>11} "
              f"{'lap time s':>10} {'mean speed':>10} {'min V':>6} {'steps/s':>8}"
              + (f" {'|d steer|':>9} {'|d long|':>8}" if args.action_steps else ""))
    rows = []
    for spec in args.drivers:
        driver = make_driver(spec)
        t0 = time.perf_counter()
        eps = [run_episode(env, driver, s, record=args.action_steps, max_steps=args.max_steps)
               for s in tqdm(seeds, desc=spec, leave=False)]
        wall = time.perf_counter() - t0
        steps = sum(e.steps for e in eps)
        laps = [e.lap_time for e in eps if e.lap_complete]
        rows.append(
            f"{spec:<28} {np.mean([e.clean_lap for e in eps]):>9.0%} {np.mean([e.lap_complete for e in eps]):>8.0%} "
            f"{np.mean([e.collision_steps > 0 for e in eps]):>12.0%} "
            f"{np.mean([e.off_road_steps > 0 for e in eps]):>11.0%} "
            f"{(np.mean(laps) if laps else float('nan')):>10.1f} {np.mean([e.mean_speed for e in eps]):>10.1f} "
            f"{np.median([e.min_sdf for e in eps]):>6.2f} "
            f"{steps / wall:>8.0f}"
        )
        if args.action_steps:
            d = np.mean([np.abs(np.diff(e.data["action"], axis=0)).mean(axis=0) for e in eps], axis=0)
            rows[-1] += f" {d[0]:>9.3f} {d[1]:>8.3f}"
        print(rows[-1] if len(rows) > 1 else header + "\n" + rows[-1], flush=True)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
