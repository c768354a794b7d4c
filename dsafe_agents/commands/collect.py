"""Collect driving demonstrations into a Zarr dataset (expert, human presets, a mix, SB3 policies).

Examples::

    dsafe collect --driver expert --episodes 200 --only-safe --out data/copilot.zarr
    dsafe collect --driver human:careful human:average human:novice human:distracted human:aggressive \\
        --episodes 200 --out data/eval.zarr

Attempt k drives seed SEED+k with the k-th driver (round robin). Episodes are
written one by one: an interrupted run keeps every finished episode, and the
same command run again resumes. --only-safe drops episodes with a collision
or an off-road step (the curated D_copilot of the paper).
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--driver", nargs="+", default=["expert"], metavar="SPEC",
                        help="driver(s): expert, human:<preset>, centerline, sb3:PATH.zip; several make a mixed "
                        "dataset (round robin)")
    parser.add_argument("--episodes", type=int, default=200, help="episodes this collection keeps in the store")
    parser.add_argument("--out", type=Path, required=True, help="the .zarr store (created or appended to)")
    parser.add_argument("--seed", type=int, default=0, help="seed of the first attempt (attempt k uses SEED+k)")
    parser.add_argument("--only-safe", action="store_true", help="drop episodes with a collision or off-road step")
    parser.add_argument("--env-id", default="DSafeCarRacing-v0", help="Gymnasium env id")
    parser.add_argument("--env-kwargs", default="{}", help="JSON dict of env arguments, e.g. '{\"num_obstacles\": 8}'")
    parser.add_argument("--max-attempts", type=int, default=None, help="stop after this many attempts "
                        "(default 20 x episodes)")
    parser.add_argument("--no-progress", action="store_true", help="no progress bar")


def run(args: argparse.Namespace) -> int:
    import time

    from dsafe_agents.data.collect import collect

    try:
        env_kwargs = json.loads(args.env_kwargs)
    except json.JSONDecodeError as e:
        raise SystemExit(f"--env-kwargs must be a JSON object, got {args.env_kwargs!r}: {e}") from e
    if not isinstance(env_kwargs, dict):
        raise SystemExit(f"--env-kwargs must be a JSON object, got {args.env_kwargs!r}")
    t0 = time.perf_counter()
    try:
        s = collect(args.out, args.driver, args.episodes, seed=args.seed, only_safe=args.only_safe,
                    env_id=args.env_id, env_kwargs=env_kwargs, max_attempts=args.max_attempts,
                    progress=not args.no_progress)
    except (ValueError, RuntimeError) as e:
        print(f"dsafe collect: {e}")
        return 2
    wall = time.perf_counter() - t0
    print(f"{args.out}: kept {s['kept']} new episodes ({s['steps']} steps), dropped {s['dropped']}, "
          f"{s['episodes']}/{args.episodes} in this collection after {s['attempts']} attempts; "
          f"store holds {s['store_episodes']} episodes, {s['store_steps']} steps; {wall:.1f} s")
    return 0
