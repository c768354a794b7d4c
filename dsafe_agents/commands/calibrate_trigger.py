"""Choose the risk trigger's horizon, threshold, persistence, warm-up, margin and inaction check from drives.

Drives D_eval's presets and the expert unassisted on validation track seeds (disjoint from the datasets'
and the benchmark's), records the certificate of every evaluator sample and of the held command at every
replan for every horizon, and replays the grid of trigger settings on those traces with the trigger's own
rule (``dsafe_agents/evaluation/trigger_calibration.py``). Writes to ``--out``: ``drives.npz`` (the traces;
reused by a later run with the same drive settings), ``trigger.json`` (the chosen setting, its scores,
the config), ``config.json`` (the chosen trigger as a partial configuration: ``dsafe benchmark --config``,
``dsafe ship --config``), ``grid.csv`` (every setting) and ``trigger_calibration.png``.
"""

from __future__ import annotations

import argparse
from pathlib import Path

from dsafe_agents.commands._common import (
    add_config_arguments,
    add_model_arguments,
    load_models,
    resolve_config,
    usage_error,
)


def _ints(s: str) -> tuple[int, ...]:
    return tuple(int(x) for x in s.split(",") if x)


def _floats(s: str) -> tuple[float, ...]:
    return tuple(float(x) for x in s.split(",") if x)


def add_arguments(parser: argparse.ArgumentParser) -> None:
    from dsafe_agents.evaluation.trigger_calibration import OBJECTIVES, CalibrationConfig

    d = CalibrationConfig
    parser.add_argument("--out", type=Path, required=True, help="output folder")
    add_model_arguments(parser, copilot=False)
    parser.add_argument("--drivers", default=",".join(d.drivers), help="comma-separated driver specs")
    parser.add_argument("--episodes", type=int, default=d.episodes, help="track seeds per driver")
    parser.add_argument("--seed", type=int, default=d.seed, help="first validation track seed")
    parser.add_argument("--max-steps", type=int, default=d.max_steps, help="step limit per drive")
    parser.add_argument("--horizons", type=_ints, default=d.horizons, help="risk horizons to replay (steps)")
    parser.add_argument("--thresholds", type=_floats, default=d.thresholds, help="eta values to replay")
    parser.add_argument("--consecutive", type=_ints, default=d.consecutive, help="consecutive risky replans")
    parser.add_argument("--warmups", type=_ints, default=d.warmups, help="warm-up steps")
    parser.add_argument("--margins", type=_floats, default=d.margins, help="risk margins to replay (world units)")
    parser.add_argument("--inaction", default="both", choices=["both", "on", "off"],
                        help="replay the held-command check on, off or both")
    parser.add_argument("--min-lead", type=float, default=d.min_lead, help="a trigger closer to failure is late (s)")
    parser.add_argument("--max-lead", type=float, default=d.max_lead, help="a trigger further ahead is early (s)")
    parser.add_argument("--workers", type=int, default=d.workers, help="worker processes")
    parser.add_argument("--objective", choices=list(OBJECTIVES), default=d.objective,
                        help="what the chosen setting maximises (see the module docs)")
    add_config_arguments(parser)
    parser.add_argument("--no-progress", action="store_true", help="no progress bar")


def run(args: argparse.Namespace) -> int:
    import json

    from dsafe_agents.commands._common import write_config
    from dsafe_agents.evaluation import plots
    from dsafe_agents.evaluation.trigger_calibration import CalibrationConfig, calibrate

    assist = resolve_config(args, "calibrate-trigger")
    try:
        cfg = CalibrationConfig(
            drivers=tuple(s for s in args.drivers.split(",") if s), episodes=args.episodes, seed=args.seed,
            max_steps=args.max_steps, horizons=args.horizons, thresholds=args.thresholds,
            consecutive=args.consecutive, warmups=args.warmups, margins=args.margins,
            inaction={"both": (False, True), "on": (True,), "off": (False,)}[args.inaction],
            min_lead=args.min_lead, max_lead=args.max_lead, workers=args.workers, objective=args.objective,
            assist=assist,
        )
    except ValueError as e:
        raise usage_error("calibrate-trigger", e) from e
    # the drives score only the evaluator's plans; the wrapper around them needs some copilot: the shipped one
    models = load_models(args)
    args.out.mkdir(parents=True, exist_ok=True)
    write_config(args.out, cfg, "calibration_config.json")
    print(f"config: {json.dumps(cfg.to_dict())}")
    doc = calibrate(cfg, models, args.out, progress=not args.no_progress)
    drives, rows = doc["drives"], doc["rows"]
    fails = sum(d["failure"] is not None for d in drives)
    how = f"reusing the {len(drives)} drives of {args.out / 'drives.npz'}" if doc["drives_reused"] else \
        f"{len(drives)} validation drives in {doc['drive_wall_s']:.0f} s"
    print(f"{how}, {fails} with a failure")
    print("| horizon | eta | consecutive | warm-up | margin | inaction | timely | early | late | missed | false alarms "
          "| J | lead (s) |")
    print("|---|---|---|---|---|---|---|---|---|---|---|---|---|")
    paper = doc["paper_setting_scores"]
    for r in ([paper] if paper else []) + rows[:8]:
        lead = "–" if r["lead_mean_s"] is None else f"{r['lead_mean_s']:.1f}"
        print(f"| {r['horizon']} | {r['threshold']} | {r['consecutive']} | {r['warmup']} | "
              f"{r['margin']} | {'on' if r['inaction'] else 'off'} | "
              f"{r['timely']}/{r['failing']} | {r['early']} | {r['late']} | {r['missed']} | "
              f"{r['alarm']}/{r['safe']} | {r['J']:.2f} | {lead} |")
    print(f"(first row: the paper's setting) chosen: {doc['setting']}")
    print(f"wrote {plots.plot_trigger_calibration(rows, cfg, args.out)}")
    print(f"wrote {args.out / 'trigger.json'} and {args.out / 'config.json'}")
    return 0
