"""Identify the kinematic bicycle surrogate F_hat from recorded rollouts (Sec. II-F).

Fits on the training episodes of one or more Zarr demonstration stores and
reports the surrogate's position and heading error after 1.5 s and 3 s on
held-out episodes, next to the unfitted defaults
(``dsafe_agents/training/surrogate_fit.py``).
"""

from __future__ import annotations

import argparse
from pathlib import Path

from dsafe_agents.commands._common import usage_error


def add_arguments(parser: argparse.ArgumentParser) -> None:
    from dsafe_agents.surrogate import FitConfig
    from dsafe_agents.training.surrogate_fit import SurrogateJob

    parser.add_argument("--data", type=Path, nargs="+", required=True, help="Zarr demonstration store(s)")
    parser.add_argument("--out", type=Path, required=True, help="output JSON file of the fitted parameters")
    parser.add_argument("--iterations", type=int, default=FitConfig.iterations, help="Adam steps")
    parser.add_argument("--horizon", type=int, default=FitConfig.horizon,
                        help="rollout length of the fitting loss (steps)")
    parser.add_argument("--val-fraction", type=float, default=SurrogateJob.val_fraction,
                        help="fraction of episodes held out, in (0, 1)")
    parser.add_argument("--seed", type=int, default=FitConfig.seed, help="seed of the split and of the fit's windows")
    parser.add_argument("--no-progress", action="store_true", help="no progress bar")


def run(args: argparse.Namespace) -> int:
    from dsafe_agents.surrogate import FitConfig
    from dsafe_agents.training.surrogate_fit import REPORT_HORIZONS, SurrogateJob, fit_surrogate_job
    from dsafe_env.kinematics import CONTROL_PERIOD

    try:
        job = SurrogateJob(data=tuple(args.data), out=args.out, val_fraction=args.val_fraction,
                           fit=FitConfig(horizon=args.horizon, iterations=args.iterations, seed=args.seed),
                           progress=not args.no_progress)
        model, report = fit_surrogate_job(job)
    except (ValueError, FileNotFoundError) as e:
        raise usage_error("fit-dynamics", e) from e
    print(f"fitted parameters: {model.to_params()}")
    print(f"held-out error  (position in world units, heading in rad), fit took {report['fit_seconds']:.1f} s:")
    (short, a), (long, b) = ((h * CONTROL_PERIOD, label) for h, label in REPORT_HORIZONS)
    for name in ("default", "fitted"):
        print(
            f"  {name:8s} after {short:g} s: pos {report[f'{name}_pos_err_{a}_mean']:.2f} mean / "
            f"{report[f'{name}_pos_err_{a}_median']:.2f} median, heading {report[f'{name}_heading_err_{a}_mean']:.3f}"
            f" | after {long:g} s: pos {report[f'{name}_pos_err_{b}_mean']:.2f} mean / "
            f"{report[f'{name}_pos_err_{b}_median']:.2f} median, heading {report[f'{name}_heading_err_{b}_mean']:.3f}"
        )
    print(f"wrote {args.out}")
    return 0
