"""Regenerate the component ablations and baseline comparisons (Tables I, II, IV, V; Sec. IV-B, IV-C).

``dsafe ablate --out runs/ablate_quick --budget quick`` trains, with one budget for every
variant: the visual encoder; the evaluator variants of Table I (default 20/30, w/o position,
w/o action, w/o vision, a flat window, observation 15/25, prediction 25/35) on ``--eval-data``; the copilot
variants of Table II (default 10/15, w/o position, w/o vision, observation 5/15, prediction
10/20) on ``--copilot-data``; and LSTM-GMM and BET in both roles (Tables IV, V), all as the
jobs of ``dsafe train`` (so the same data, horizons, split, optimiser and seed). Then it
measures each with ``dsafe_agents/evaluation/component_metrics.py`` (evaluators: minADE-K / minAOE-K
on the held-out episodes of ``--eval-data``, or on every episode of ``--test-data``; copilots: F1 /
collision / off-road by simulator execution on ``--tracks`` tracks of ``--eval-data`` × ``--trials``),
and writes one JSON record per variant under ``OUT/records/``, ``OUT/tables.md`` (the four Markdown
tables) and ``OUT/ablate.json`` (config, budget, wall times). Finished stages are reused when the command
is run again (``dsafe_agents/evaluation/ablation.py``). ``--workers N`` (``--backend processes|ray``) trains and
measures N checkpoints at once, after the shared encoder.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from dsafe_agents.commands._common import ONE_WORKER, add_executor_arguments, executor_of, usage_error


def add_arguments(parser: argparse.ArgumentParser) -> None:
    from dsafe_agents.evaluation.ablation import BUDGETS, OVERRIDES, TABLES, AblationConfig, override_flag

    parser.add_argument("--out", type=Path, required=True, help="run folder (checkpoints, records, tables.md)")
    parser.add_argument("--budget", choices=sorted(BUDGETS), default=AblationConfig.budget,
                        help="training/evaluation budget")
    for name, what in OVERRIDES.items():
        parser.add_argument(override_flag(name), dest=name, type=int, default=None,
                            help=f"override the budget's {what}")
    parser.add_argument("--eval-data", type=Path, default=AblationConfig.eval_data, help="human store (evaluator)")
    parser.add_argument("--copilot-data", type=Path, default=AblationConfig.copilot_data,
                        help="expert store (copilot)")
    parser.add_argument("--test-data", type=Path, default=None,
                        help="store whose every episode gives evaluator test windows (default: the held-out episodes "
                             "of --eval-data)")
    parser.add_argument("--tables", nargs="+", choices=TABLES, default=list(TABLES), help="which tables")
    parser.add_argument("--no-guided", action="store_true",
                        help="copilot tables with unguided diffusion plans only (without it: guided, and the default "
                             "copilot also unguided)")
    parser.add_argument("--dynamics", type=Path, default=None,
                        help="bicycle-model JSON of F_hat (from `dsafe fit-dynamics`) for rollouts, the certificate "
                             "check and guidance (default: the shipped one)")
    parser.add_argument("--fit-dynamics", action="store_true",
                        help="first identify F_hat on both stores (OUT/bicycle_fitted.json) and use it instead of "
                             "--dynamics")
    parser.add_argument("--seed", type=int, default=AblationConfig.seed,
                        help="seed of splits, initialisations and sampling")
    add_executor_arguments(parser, workers=ONE_WORKER, what="trainings")
    parser.add_argument("--no-progress", action="store_true", help="no progress bars")


def run(args: argparse.Namespace) -> int:
    from dsafe_agents.evaluation.ablation import OVERRIDES, AblationConfig, run_ablation

    try:
        config = AblationConfig(
            out=args.out, budget=args.budget,
            overrides={k: getattr(args, k) for k in OVERRIDES if getattr(args, k) is not None},
            eval_data=args.eval_data, copilot_data=args.copilot_data, test_data=args.test_data,
            tables=tuple(args.tables),
            guided=not args.no_guided, dynamics=args.dynamics, fit_dynamics=args.fit_dynamics, seed=args.seed,
            progress=not args.no_progress)
        for p in config.stores:
            if not p.exists():
                raise ValueError(f"store not found: {p}")
    except ValueError as e:
        raise usage_error("ablate", e) from e
    executor = executor_of(args, "ablate")
    try:
        result = run_ablation(config, executor=executor)
    except (ValueError, RuntimeError, OSError) as e:  # a stage failed; the finished ones are kept
        print(f"dsafe ablate: error: {e}", file=sys.stderr)
        return 1
    total = result["stage_wall_s_total"]
    print("\n" + result["tables_md"])
    print(f"wall time of this invocation {result['wall_s_this_invocation']:.0f} s (all stages ever run in "
          f"{args.out}: {total:.0f} s)")
    print(f"wrote {args.out / 'tables.md'}, {args.out / 'ablate.json'}, {args.out / 'records'}/")
    return 0
