"""How long before each unassisted failure its cause began: the lead time that any trigger could have.

Every driver drives the benchmark's track seeds alone (the counterfactual of the primary table). The human
presets log their discrete events (``HumanDriver.events``): attention lapses, in which the last command is
held, and swerves, both started by a coin flip at every step (a memoryless process: nothing before the onset
tells it is coming). A failure is put down to the last lapse or swerve that started at most ``--window``
seconds before it; the rest are failures without such an event (a bend taken too fast, a late reaction to an
obstacle, steering noise). Printed per driver and cause: the failures, the median time from the onset to the
failure, and how many of them start at least ``0.5 s + --detect`` before the failure, the most that a trigger
which needs ``--detect`` seconds of the event to tell it from a driver's ordinary corrections could announce
0.5 s ahead. With ``--drives RUN``, the recorded first takeover of each assisted drive is put beside it.

Usage: ``python benchmarks/failure_onsets.py [--episodes 30] [--seed 100000] [--window 3] [--detect 0.1]
[--drives runs/drives]``
"""

from __future__ import annotations

import argparse
import json
import os
from collections import defaultdict
from pathlib import Path

os.environ.setdefault("SDL_VIDEODRIVER", "dummy")

import gymnasium as gym  # noqa: E402
import numpy as np  # noqa: E402
from tqdm import tqdm  # noqa: E402

import dsafe_env  # noqa: E402,F401
from dsafe_agents.drivers import make_driver  # noqa: E402
from dsafe_agents.evaluation.drives import DRIVERS, LEAD_GOAL  # noqa: E402
from dsafe_env.kinematics import CONTROL_PERIOD  # noqa: E402

EVENT_KINDS = ("lapse", "swerve")


def failure_and_events(driver: str, seed: int, steps: int) -> tuple[int | None, list[tuple[int, str]], bool]:
    """The first failure step of a drive alone (None: none), the driver's logged events and whether it collided."""
    env = gym.make("DSafeCarRacing-v0", max_episode_steps=steps)
    drv = make_driver(driver)
    obs, info = env.reset(seed=seed)
    drv.reset(env, seed=seed)
    failure, collided = None, False
    for t in range(steps):
        obs, _, term, trunc, info = env.step(drv.act(obs, info))
        if info["sdf"] <= 0 or info["collision"]:
            failure, collided = t, bool(info["collision"])
            break
        if term or trunc:
            break
    env.close()
    return failure, list(getattr(drv, "events", [])), collided


def cause(failure: int, events: list[tuple[int, str]], collided: bool, window_steps: int) -> tuple[str, int | None]:
    """The failure's cause and the step its event started: the last lapse or swerve at most ``window_steps`` before."""
    onsets = [(t, text.split()[0]) for t, text in events if text.split()[0] in EVENT_KINDS
              and failure - window_steps <= t <= failure]
    if onsets:
        t, kind = max(onsets)
        return kind, t
    return ("collision, no event" if collided else "off the road, no event"), None


def first_takeovers(run: Path) -> dict[tuple[str, int], int | None]:
    """``(driver, seed) -> first takeover step`` of a ``dsafe benchmark`` run's ``drives.json``."""
    data = json.loads((run / "drives.json").read_text())
    records = data["records"] if isinstance(data, dict) else data
    return {(r["driver"], int(r["seed"])): r["first_takeover"] for r in records}


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--drivers", default=",".join(d for d in DRIVERS if d.startswith("human:")),
                   help="comma-separated driver specs")
    p.add_argument("--episodes", type=int, default=30, help="track seeds per driver, from --seed")
    p.add_argument("--seed", type=int, default=100_000, help="first track seed (the benchmark's)")
    p.add_argument("--steps", type=int, default=400, help="steps per drive (10 Hz)")
    p.add_argument("--window", type=float, default=3.0, help="seconds before a failure an event may start")
    p.add_argument("--detect", type=float, default=0.1, help="seconds of an event a trigger needs to see it")
    p.add_argument("--drives", type=Path, default=None, help="a dsafe benchmark run: its first takeovers beside")
    args = p.parse_args()
    for name in ("episodes", "steps"):
        if getattr(args, name) < 1:
            p.error(f"--{name} must be at least 1, got {getattr(args, name)}")
    if args.window <= 0 or args.detect < 0:
        p.error(f"--window must be > 0 and --detect >= 0, got {args.window} and {args.detect}")
    takeovers = first_takeovers(args.drives) if args.drives else {}
    need = LEAD_GOAL + args.detect
    rows: dict[tuple[str, str], list[tuple[float | None, float | None]]] = defaultdict(list)
    jobs = [(d, s) for d in args.drivers.split(",") if d for s in range(args.seed, args.seed + args.episodes)]
    for driver, seed in tqdm(jobs, desc="drives alone"):
        failure, events, collided = failure_and_events(driver, seed, args.steps)
        if failure is None:
            continue
        kind, onset = cause(failure, events, collided, round(args.window / CONTROL_PERIOD))
        lead = None if onset is None else (failure - onset) * CONTROL_PERIOD
        first = takeovers.get((driver, seed))
        taken = None if first is None or first > failure else (failure - first) * CONTROL_PERIOD
        rows[(driver, kind)].append((lead, taken))
    print(f"| driver | cause | failures | onset to failure, median (s) | onset >= {need:.1f} s ahead |"
          + (" first takeover >= 0.5 s ahead |" if takeovers else ""))
    print("|---|---|---|---|---|" + ("---|" if takeovers else ""))
    for (driver, kind), items in sorted(rows.items()):
        leads = [lead for lead, _ in items if lead is not None]
        med = f"{np.median(leads):.1f}" if leads else "–"
        early = f"{sum(lead >= need - 1e-9 for lead in leads)}" if leads else "–"
        line = f"| {driver} | {kind} | {len(items)} | {med} | {early} |"
        if takeovers:
            line += f" {sum(t is not None and t >= LEAD_GOAL - 1e-9 for _, t in items)} |"
        print(line)


if __name__ == "__main__":
    main()
