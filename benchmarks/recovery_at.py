"""Each recovery manoeuvre from given steps of one unassisted drive: what ``F_hat`` certifies beside what the car does.

The driver drives the seed alone; at each ``STEP`` the drive is replayed up to that step in the simulator and
every manoeuvre of ``trigger.recovery`` (the shipped family, or ``--set`` overrides) is run there for its
horizon. Printed per manoeuvre: its steering and longitudinal command, ``F_hat``'s clearance (the lowest
``V`` along its rollout minus the trigger's margin at that speed and path, ``dsafe_agents.risk``: positive is
certified) and the lowest ``V`` the simulated car reaches (negative: off the road). Where a certified
manoeuvre leaves the road, ``F_hat`` is optimistic by more than the margin.

Usage: ``python benchmarks/recovery_at.py DRIVER SEED STEP [STEP ...] [--set trigger.recovery.NAME=VALUE ...]``
"""

from __future__ import annotations

import argparse
import os

os.environ.setdefault("SDL_VIDEODRIVER", "dummy")

import gymnasium as gym  # noqa: E402
import numpy as np  # noqa: E402
import torch  # noqa: E402
from recoverability_replay import alone  # noqa: E402
from recovery_fidelity import add_drive_steps, parse_drive_steps, simulated_min_v  # noqa: E402

import dsafe_env  # noqa: E402,F401
from dsafe_agents.risk import certificate_clearance, speed_margin  # noqa: E402
from dsafe_agents.surrogate import BicycleModel  # noqa: E402


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    add_drive_steps(parser, example="human:aggressive", steps_help="steps of the drive to test the manoeuvres from")
    args, rec = parse_drive_steps(parser)
    manoeuvres, dynamics = rec.manoeuvres(), BicycleModel.default()
    env = gym.make("DSafeCarRacing-v0", max_episode_steps=max(args.steps) + rec.horizon + 1)
    actions = list(alone(args.driver, args.seed, max(args.steps) + 1)[1])
    print("| step | speed | steer, longitudinal | F_hat clearance | simulator: lowest V |")
    print("|---|---|---|---|---|")
    for t in sorted(args.steps):
        if t >= len(actions):
            print(f"step {t}: the drive ended at step {len(actions) - 1}")
            break
        for plan in manoeuvres:
            low, start = simulated_min_v(env, args.seed, actions[:t], plan.numpy())
            speed = float(np.linalg.norm(start[3:5]))
            cap = speed_margin(rec.margin, speed, rec.margin_per_speed, rec.margin_speed)
            _, clear = certificate_clearance(env.unwrapped.certificate, dynamics, start, plan,
                                             torch.as_tensor(actions[t - 1]), margin=cap, per_unit=rec.margin_per_unit)
            print(f"| {t} | {speed:.1f} | {float(plan[0, 0]):+.2f}, {float(plan[0, 1]):+.2f} | {float(clear):+.2f} | "
                  f"{low:+.2f} |")
    env.close()


if __name__ == "__main__":
    main()
