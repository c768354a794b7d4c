"""The recoverability check with the simulator in place of ``F_hat``: how far a perfect surrogate would move it.

The driver drives the seed alone. At each ``STEP`` the trigger's check is asked twice:

* as shipped (``F_hat`` or the learned surrogate of ``trigger.recovery.surrogate``, the margin for its error):
  the held steps of the driver's command after which no manoeuvre is certified (``steps_to_unrecoverable``;
  -1: none within the lookahead, so no takeover);
* in the simulator: the drive is replayed up to the step, the driver's command is held ``l`` steps
  (``l = 0 .. lookahead``) and then each manoeuvre of ``trigger.recovery`` runs for its horizon. Printed per
  ``l`` is the lowest ``V`` (collision: -1) of the best manoeuvre over the held and the manoeuvre's steps:
  the true clearance that the check estimates. A check with a perfect surrogate and margin ``m`` fires where
  one of them is below ``m``.

Usage: ``python benchmarks/recoverability_oracle.py DRIVER SEED STEP [STEP ...] [--set trigger.recovery.NAME=VALUE]``
"""

from __future__ import annotations

import argparse
import os

os.environ.setdefault("SDL_VIDEODRIVER", "dummy")

import gymnasium as gym  # noqa: E402
import numpy as np  # noqa: E402
from recoverability_replay import alone  # noqa: E402
from recovery_fidelity import add_drive_steps, parse_drive_steps, simulated_min_v  # noqa: E402

import dsafe_env  # noqa: E402,F401
from dsafe_agents.recovery import steps_to_unrecoverable  # noqa: E402
from dsafe_agents.surrogate import BicycleModel  # noqa: E402


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    add_drive_steps(parser, example="human:novice", steps_help="steps of the drive to ask the check at")
    args, rec = parse_drive_steps(parser)
    manoeuvres, dynamics = rec.manoeuvres(), BicycleModel.default()
    states, actions, _, certificate = alone(args.driver, args.seed, max(args.steps) + 1)
    env = gym.make("DSafeCarRacing-v0", max_episode_steps=max(args.steps) + rec.lookahead + rec.horizon + 1)
    held_cols = " | ".join(f"simulator, held {n}" for n in range(rec.lookahead + 1))
    print(f"| step | speed | check: held steps to unrecoverable | {held_cols} |")
    print("|---|---|---|" + "---|" * (rec.lookahead + 1))
    for t in sorted(args.steps):
        if t >= len(actions):
            print(f"step {t}: the drive ended at step {len(actions) - 1}")
            break
        prefix, command = list(actions[:t]), actions[t]
        check = rec.check_dynamics(dynamics, certificate, states[t], states[t - 1])
        held = int(steps_to_unrecoverable(certificate, check, states[t], command, manoeuvres, max_held=rec.lookahead,
                                          margin=rec.margin, margin_per_unit=rec.margin_per_unit,
                                          prev_actions=actions[t - 1], margin_per_speed=rec.margin_per_speed,
                                          margin_speed=rec.margin_speed)[0])
        best = [max(simulated_min_v(env, args.seed, prefix, np.concatenate([np.tile(command, (n, 1)), plan]))[0]
                    for plan in manoeuvres.numpy()) for n in range(rec.lookahead + 1)]
        speed = float(np.linalg.norm(states[t][3:5]))
        print(f"| {t} | {speed:.1f} | {held} | " + " | ".join(f"{b:+.2f}" for b in best) + " |")
    env.close()


if __name__ == "__main__":
    main()
