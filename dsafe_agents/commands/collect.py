"""Collect driving demonstrations into a Zarr dataset (expert, human presets, a mix, SB3 policies).

Examples::

    dsafe collect --drivers expert --episodes 200 --only-safe --out data/copilot.zarr
    dsafe collect --drivers human:careful,human:average,human:novice,human:distracted,human:aggressive \\
        --episodes 200 --out data/eval.zarr

Attempt k drives seed SEED+k with the k-th driver (round robin). Episodes are
written one by one: an interrupted run keeps every finished episode, and the
same command run again resumes. --only-safe drops episodes with a collision
or an off-road step (the curated D_copilot of the paper). Every argument,
the drivers and the env are checked before anything is written; a bad one
exits with code 2 and leaves the disk as it was. --zarr-format 2 writes a
store that zarr 2 and diffusion_policy's ReplayBuffer open (docs/datasets.md).
--workers N (--backend processes|ray) drives N attempts at once; they are
written in attempt order, so the store is the same as with one worker.
keyboard and joystick are driven by a person, who needs a window
(--env-kwargs '{"render_mode": "human"}') and, for joystick, a connected
gamepad; without them the command stops before anything is written
(examples/play.py records hand drives too).
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

from dsafe_agents.commands._common import (
    ONE_WORKER,
    add_executor_arguments,
    backend_of,
    driver_list,
    executor_of,
    usage_error,
)

MANUAL_DRIVERS = ("keyboard", "joystick")  # the drivers a person drives, in a window


def add_arguments(parser: argparse.ArgumentParser) -> None:
    from dsafe_agents.data.collect import CollectConfig
    from dsafe_agents.drivers.registry import driver_specs

    parser.add_argument("--drivers", type=driver_list, default=CollectConfig.drivers, metavar="SPEC[,SPEC...]",
                        help=f"comma-separated drivers: {', '.join(driver_specs())} or sb3:PATH.zip; several make a "
                        "mixed dataset (round robin)")
    parser.add_argument("--episodes", type=int, default=CollectConfig.episodes,
                        help="episodes this collection keeps in the store")
    parser.add_argument("--out", type=Path, required=True, help="the .zarr store (created or appended to)")
    parser.add_argument("--seed", type=int, default=CollectConfig.seed,
                        help="seed of the first attempt (attempt k uses SEED+k)")
    parser.add_argument("--only-safe", action="store_true", help="drop episodes with a collision or off-road step")
    parser.add_argument("--env-id", default=CollectConfig.env_id, help="Gymnasium env id")
    parser.add_argument("--env-kwargs", default="{}", help="JSON dict of env arguments, e.g. '{\"num_obstacles\": 8}'")
    parser.add_argument("--max-attempts", type=int, default=None,
                        help="stop after this many attempts (default: 20 x episodes)")
    parser.add_argument("--zarr-format", type=int, choices=(2, 3), default=None,
                        help="Zarr format of a new store: 2 for zarr 2 / diffusion_policy, or 3 (default: 3); an "
                        "existing store keeps its own")
    parser.add_argument("--starts", choices=("start-line", "off-nominal"), default="start-line",
                        help="where each episode starts: on the start line, or at a standstill off-nominal pose "
                        "(near an obstacle or the edge, or angled to the road: the recoveries a copilot needs)")
    parser.add_argument("--max-steps", type=int, default=None, help="end every episode after this many steps")
    add_executor_arguments(parser, workers=ONE_WORKER, what="attempts")
    parser.add_argument("--no-progress", action="store_true", help="no progress bar")


def parse_env_kwargs(text: str) -> dict:
    """The ``--env-kwargs`` JSON object; ValueError naming the text otherwise."""
    try:
        value = json.loads(text)
    except json.JSONDecodeError as e:
        raise ValueError(f"--env-kwargs must be a JSON object, got {text!r}: {e}") from e
    if not isinstance(value, dict):
        raise ValueError(f"--env-kwargs must be a JSON object, got {text!r}")
    return value


def check_manual_drivers(drivers: tuple[str, ...], env_kwargs: dict, backend: str) -> None:
    """Refuse (ValueError naming the driver) a keyboard or joystick driver that no person could drive: no window
    is opened (``render_mode`` is not ``"human"``), the episodes run in other processes than this one's window
    (``backend`` is not ``local``), or no gamepad is connected."""
    manual = [d for d in drivers if d in MANUAL_DRIVERS]
    if not manual:
        return
    if backend != "local":
        raise ValueError(f"--drivers {manual[0]}: a person drives it in this process's window; collect it with "
                         f"--backend local (one worker), not {backend}")
    if env_kwargs.get("render_mode") != "human":
        raise ValueError(f"--drivers {manual[0]}: a person drives it in a window, and this collection opens none; "
                         "pass --env-kwargs '{\"render_mode\": \"human\"}' or record with examples/play.py --input "
                         f"{manual[0]} --out STORE")
    if "joystick" in manual:
        from dsafe_agents.drivers.manual import JoystickDriver

        try:
            JoystickDriver(require_device=True).reset()
        except RuntimeError as e:
            raise ValueError(f"--drivers joystick: {e}; connect a gamepad") from e


def run(args: argparse.Namespace) -> int:
    import sys
    import time

    from dsafe_agents.data.collect import CollectConfig, collect_dataset

    t0 = time.perf_counter()
    try:
        env_kwargs = parse_env_kwargs(args.env_kwargs)
        check_manual_drivers(args.drivers, env_kwargs, backend_of(args))
        config = CollectConfig(out=args.out, drivers=args.drivers, episodes=args.episodes, seed=args.seed,
                               only_safe=args.only_safe, env_id=args.env_id,
                               env_kwargs=env_kwargs, max_attempts=args.max_attempts,
                               zarr_format=args.zarr_format, progress=not args.no_progress,
                               executor=executor_of(args, "collect"),
                               starts=None if args.starts == "start-line" else "off_nominal", max_steps=args.max_steps)
        s = collect_dataset(config)
    except (ValueError, RuntimeError) as e:  # bad arguments, a store that cannot be appended to, no progress
        return usage_error("collect", e).code
    except OSError as e:  # the disk refused a write
        print(f"dsafe collect: error: {e}", file=sys.stderr)
        return 1
    wall = time.perf_counter() - t0
    print(f"{args.out}: kept {s['kept']} new episodes ({s['steps']} steps), dropped {s['dropped']}, "
          f"{s['episodes']}/{args.episodes} in this collection after {s['attempts']} attempts; "
          f"store holds {s['store_episodes']} episodes, {s['store_steps']} steps; {wall:.1f} s")
    return 0
