"""Fit the learned surrogate of the recoverability check (beyond the paper).

Drives the calibration drivers with recovery manoeuvres mixed in (:mod:`dsafe_agents.data.manoeuvres`, track
seeds 3000+ by default, disjoint from every other seed range of the project), fits
:class:`~dsafe_agents.learned_surrogate.LearnedSurrogate` on their one-step transitions, and prints its error on
the held-out drives' manoeuvres beside the shipped ``F_hat``'s. ``trigger.recovery.surrogate`` names the file.
"""

from __future__ import annotations

import argparse
from pathlib import Path

from dsafe_agents.commands._common import driver_list, usage_error


def add_arguments(parser: argparse.ArgumentParser) -> None:
    from dsafe_agents.data.manoeuvres import FIRST_SEED
    from dsafe_agents.evaluation.pipeline import SIZES
    from dsafe_agents.evaluation.trigger_calibration import CALIBRATION_DRIVERS
    from dsafe_agents.learned_surrogate import LearnedSurrogateFit

    d, shipped = LearnedSurrogateFit(), SIZES["default"]  # the drives of the shipped surrogate's fit
    parser.add_argument("--out", type=Path, required=True, help="output file of the fitted model (.pt)")
    parser.add_argument("--drivers", type=driver_list, default=CALIBRATION_DRIVERS, metavar="SPEC[,SPEC...]",
                        help="comma-separated drivers of the drives")
    parser.add_argument("--episodes", type=int, default=shipped.surrogate_seeds,
                        help="track seeds per driver (the shipped surrogate's)")
    parser.add_argument("--seed", type=int, default=FIRST_SEED, help="first track seed")
    parser.add_argument("--max-steps", type=int, default=shipped.surrogate_steps,
                        help="steps of a drive (10 Hz; the shipped surrogate's)")
    parser.add_argument("--hidden", type=int, default=d.hidden, help="units of each hidden layer")
    parser.add_argument("--iterations", type=int, default=d.iterations, help="Adam steps")
    parser.add_argument("--lr", type=float, default=d.lr, help="Adam learning rate")
    parser.add_argument("--val-fraction", type=float, default=d.val_fraction, help="share of the drives held out")
    parser.add_argument("--fit-seed", type=int, default=d.seed, help="seed of the split, the batches and the drives")
    parser.add_argument("--no-progress", action="store_true", help="no progress bars")


def run(args: argparse.Namespace) -> int:
    from dsafe_agents.controller import SharedAutonomyConfig
    from dsafe_agents.learned_surrogate import (
        LearnedSurrogateFit,
        compare_on_manoeuvres,
        fit_recovery_surrogate_job,
        manoeuvre_errors_table,
    )

    drivers = list(args.drivers)
    try:
        if not drivers:
            raise ValueError("--drivers names no driver")
        for flag, value in (("--episodes", args.episodes), ("--max-steps", args.max_steps)):
            if value < 1:
                raise ValueError(f"{flag} must be >= 1, got {value}")
        fit = LearnedSurrogateFit(hidden=args.hidden, iterations=args.iterations, lr=args.lr,
                                  val_fraction=args.val_fraction, seed=args.fit_seed)
        family = SharedAutonomyConfig().trigger.recovery.manoeuvres().numpy()
        model, report, drives = fit_recovery_surrogate_job(
            args.out, drivers=drivers, seeds=range(args.seed, args.seed + args.episodes), steps=args.max_steps,
            family=family, fit=fit, progress=not args.no_progress)
    except ValueError as e:
        raise usage_error("fit-recovery-surrogate", e) from e
    errors = compare_on_manoeuvres(drives, report["held_out_drives"], model, horizon=family.shape[1])
    table = manoeuvre_errors_table(errors, ("F_hat", "learned"))
    report |= {"held_out_manoeuvres": int(len(errors["speed"])), "errors_table": table}
    model.save(args.out, report)
    print(f"{report['transitions']} transitions, loss {report['train_loss']:.4f} (held out {report['val_loss']:.4f}), "
          f"fit in {report['fit_seconds']:.1f} s")
    print(f"the held-out drives' manoeuvres from the road ({report['held_out_manoeuvres']}):")
    print("\n".join(table))
    print(f"wrote {args.out}")
    return 0
