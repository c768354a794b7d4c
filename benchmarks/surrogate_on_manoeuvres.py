"""The surrogates' error on the recovery manoeuvres the trigger's check counts on, by speed.

Each driver drives ``--seeds`` track seeds with recovery manoeuvres of ``trigger.recovery`` mixed in
(:mod:`dsafe_agents.data.manoeuvres`: every 2-6 s a manoeuvre, some after a sprint at full throttle). Every
manoeuvre that starts on the road is rolled out from the recorded state through the shipped ``F_hat`` and
through the learned surrogate (``--surrogate``, default the shipped ``trigger.recovery.surrogate``), and
compared with what the simulated car did. Printed by speed band and model: the position error after 3 and
15 steps (median), and on the manoeuvres near the edge (either lowest ``V`` within -1..3 units, where a
margin decides; both clipped to that band) the lowest-``V`` error, model − car (positive: optimistic, the
error the check's margin must cover), median and 90th percentile.

Usage: ``python benchmarks/surrogate_on_manoeuvres.py [--seeds 6] [--seed 60000] [--steps 400] [--surrogate FILE]``
"""

from __future__ import annotations

import argparse
import os

os.environ.setdefault("SDL_VIDEODRIVER", "dummy")

import torch  # noqa: E402

from dsafe_agents.controller import SharedAutonomyConfig  # noqa: E402
from dsafe_agents.data.manoeuvres import collect_manoeuvre_drives  # noqa: E402
from dsafe_agents.evaluation.trigger_calibration import CALIBRATION_DRIVERS  # noqa: E402
from dsafe_agents.learned_surrogate import (  # noqa: E402
    LearnedSurrogate,
    compare_on_manoeuvres,
    manoeuvre_errors_table,
)


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--drivers", default=",".join(CALIBRATION_DRIVERS), help="comma-separated driver specs")
    p.add_argument("--seeds", type=int, default=6, help="track seeds per driver, from --seed")
    p.add_argument("--seed", type=int, default=60_000, help="first track seed (development seeds)")
    p.add_argument("--steps", type=int, default=400, help="steps per drive (10 Hz)")
    p.add_argument("--surrogate", default=None, help="a learned surrogate file (default: the shipped one, if any)")
    args = p.parse_args()
    if args.seeds < 1 or args.steps < 1:
        p.error(f"--seeds and --steps must be at least 1, got {args.seeds} and {args.steps}")
    torch.set_num_threads(1)
    rec = SharedAutonomyConfig().trigger.recovery
    family = rec.manoeuvres().numpy()
    drives = collect_manoeuvre_drives([d for d in args.drivers.split(",") if d],
                                      range(args.seed, args.seed + args.seeds), steps=args.steps, family=family,
                                      seed=args.seed, progress=True)
    name = args.surrogate or rec.surrogate
    errors = compare_on_manoeuvres(drives, range(len(drives.seeds)), LearnedSurrogate.named(name) if name else None,
                                   horizon=family.shape[1])
    print(f"{len(errors['speed'])} manoeuvres started on the road")
    print("\n".join(manoeuvre_errors_table(errors, ("F_hat", "learned") if name else ("F_hat",))))


if __name__ == "__main__":
    main()
