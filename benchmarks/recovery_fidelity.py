"""Whether the recovery manoeuvres that ``F_hat`` certifies also recover the simulated car.

The recoverability trigger (``dsafe_agents/recovery.py``) counts on a manoeuvre of ``trigger.recovery`` (a
constant steering command held with braking or coasting) when it lets the driver go on. This script drives
each driver alone on a few validation seeds, and at every ``--every``-th step replays the drive up to that
step in the simulator and then runs each manoeuvre there for its horizon. For each manoeuvre it compares
the lowest certificate value the simulated car reaches with the one ``F_hat`` predicts, and prints, by speed
band and manoeuvre kind (straight or steered, braking or coasting), how often ``F_hat`` certifies a manoeuvre
(``V > margin`` along its rollout) that leaves the safe set in the simulator.

Usage: ``python benchmarks/recovery_fidelity.py [--episodes 3] [--every 20] [--steps 200] [--drivers expert,...]
[--set trigger.recovery.NAME=VALUE ...]``
"""

from __future__ import annotations

import argparse
import os
from collections import defaultdict

os.environ.setdefault("SDL_VIDEODRIVER", "dummy")

import gymnasium as gym  # noqa: E402
import numpy as np  # noqa: E402
import torch  # noqa: E402
from recoverability_replay import FIRST_SEED, alone  # noqa: E402
from tqdm import tqdm  # noqa: E402

import dsafe_env  # noqa: E402,F401
from dsafe_agents.configuration import parse_assignments  # noqa: E402
from dsafe_agents.controller import SharedAutonomyConfig  # noqa: E402
from dsafe_agents.evaluation.trigger_calibration import CALIBRATION_DRIVERS  # noqa: E402
from dsafe_agents.risk import certificate_clearance, speed_margin  # noqa: E402
from dsafe_agents.surrogate import BicycleModel  # noqa: E402
from dsafe_agents.trigger import RecoverySettings  # noqa: E402

SPEED_BANDS = (0.0, 10.0, 30.0, 50.0, float("inf"))  # world units / s


def simulated_min_v(env: gym.Env, seed: int, prefix: list[np.ndarray],
                    manoeuvre: np.ndarray) -> tuple[float, np.ndarray]:
    """Replay ``prefix`` from ``reset(seed)``, then run ``manoeuvre`` ``(T, 2)``: the lowest ``V`` it reaches and
    the state it starts from."""
    obs, info = env.reset(seed=seed)
    for a in prefix:
        obs, *_, info = env.step(a)
    start, low = obs["state"].copy(), float("inf")
    for a in manoeuvre:
        obs, _, term, trunc, info = env.step(a)
        low = min(low, float(info["sdf"]) if not info["collision"] else -1.0)
        if term or trunc:
            break
    return low, start


def add_recovery_overrides(parser: argparse.ArgumentParser) -> None:
    """``--set NAME=VALUE`` (repeatable): the overrides that :func:`recovery_settings` applies."""
    parser.add_argument("--set", action="append", default=[], metavar="NAME=VALUE", dest="overrides",
                        help="override a SharedAutonomyConfig field by its dotted name (repeatable)")


def add_drive_steps(parser: argparse.ArgumentParser, *, example: str, steps_help: str) -> None:
    """The positional ``DRIVER SEED STEP [STEP ...]`` of the scripts that look at one drive, and ``--set``."""
    parser.add_argument("driver", help=f"a driver spec, e.g. {example}")
    parser.add_argument("seed", type=int, help="track seed")
    parser.add_argument("steps", type=int, nargs="+", help=steps_help)
    add_recovery_overrides(parser)


def recovery_settings(parser: argparse.ArgumentParser, overrides: list[str]) -> RecoverySettings:
    """The shipped ``trigger.recovery`` with ``--set`` ``overrides`` (a bad one is the parser's error), on one torch
    thread."""
    torch.set_num_threads(1)
    try:
        return SharedAutonomyConfig().override(parse_assignments(overrides)).trigger.recovery
    except ValueError as e:
        parser.error(str(e))


def parse_drive_steps(parser: argparse.ArgumentParser) -> tuple[argparse.Namespace, RecoverySettings]:
    """The arguments of :func:`add_drive_steps` (a step below 1 is the parser's error) and the recovery settings."""
    args = parser.parse_args()
    if min(args.steps) < 1:
        parser.error(f"steps must be at least 1, got {min(args.steps)}")
    return args, recovery_settings(parser, args.overrides)


def band(speed: float) -> str:
    i = int(np.searchsorted(SPEED_BANDS, speed, side="right")) - 1
    return f"{SPEED_BANDS[i]:g}-{SPEED_BANDS[i + 1]:g}"


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--episodes", type=int, default=3, help="validation track seeds per driver")
    parser.add_argument("--every", type=int, default=20, help="test the manoeuvres at every this many steps")
    parser.add_argument("--steps", type=int, default=200, help="steps of a drive")
    parser.add_argument("--drivers", default=",".join(CALIBRATION_DRIVERS),
                        help="comma-separated driver specs (default: the trigger calibration's drivers)")
    add_recovery_overrides(parser)
    args = parser.parse_args()
    drivers = [d for d in args.drivers.split(",") if d]
    if not drivers:
        parser.error("--drivers names no driver")
    rec = recovery_settings(parser, args.overrides)
    manoeuvres, dynamics = rec.manoeuvres(), BicycleModel.default()
    env = gym.make("DSafeCarRacing-v0", max_episode_steps=args.steps + rec.horizon)
    counts: dict[tuple[str, str], list[int]] = defaultdict(lambda: [0, 0, 0])  # certified, of them unsafe, tested
    for d in drivers:
        for seed in tqdm(range(FIRST_SEED, FIRST_SEED + args.episodes), desc=d):
            actions = list(alone(d, seed, args.steps)[1])  # the commands up to its end or first failure
            for t in range(args.every, len(actions), args.every):
                prev = torch.as_tensor(actions[t - 1])
                for plan in manoeuvres:
                    low, start = simulated_min_v(env, seed, actions[:t], plan.numpy())
                    cap = speed_margin(rec.margin, float(np.linalg.norm(start[3:5])), rec.margin_per_speed,
                                       rec.margin_speed)  # the trigger's margin at this speed
                    _, clear = certificate_clearance(env.unwrapped.certificate, dynamics, start, plan[None], prev,
                                                     margin=cap, per_unit=rec.margin_per_unit)
                    steer, lon = float(plan[0, 0]), float(plan[0, 1])
                    kind = f"{'straight' if steer == 0 else 'steered'}, {'braking' if lon < 0 else 'coasting'}"
                    c = counts[(band(float(np.linalg.norm(start[3:5]))), kind)]
                    certified = float(clear[0]) > 0
                    c[0] += certified
                    c[1] += certified and low <= 0
                    c[2] += 1
    env.close()
    print(f"recovery margin {rec.margin}, {rec.margin_per_unit} per unit of path, up to {rec.margin_per_speed} "
          f"more per unit/s above {rec.margin_speed} units/s; {rec.horizon}-step manoeuvres")
    print("| speed (units/s) | manoeuvre | tested | certified by F_hat | of those, unsafe in the simulator |")
    print("|---|---|---|---|---|")
    for (b, kind), (cert, bad, n) in sorted(counts.items(), key=lambda kv: (float(kv[0][0].split('-')[0]), kv[0][1])):
        share = f"{bad}/{cert} ({100 * bad / cert:.0f} %)" if cert else "–"
        print(f"| {b} | {kind} | {n} | {cert} | {share} |")


if __name__ == "__main__":
    main()
