"""Calibrate the trigger on validation drives: trade-off curves, the operating point, a partial config to ship.

Every validation drive runs alone and, for each value of each trigger's threshold, assisted in closed loop
(``dsafe_agents/evaluation/trigger_calibration.py``). Writes to ``--out``: ``trigger.json`` (every curve
point: false takeovers, prevented failures, lead time; the chosen point; the config), ``config.json`` (the
chosen trigger as a partial configuration: ``dsafe benchmark --config``, ``dsafe ship --config``),
``calibration_config.json`` and ``trigger_tradeoff.png``.
"""

from __future__ import annotations

import argparse
from pathlib import Path

from dsafe_agents.commands._common import (
    add_config_arguments,
    add_model_arguments,
    add_sweep_arguments,
    driver_list,
    load_models,
    resolve_config,
    sweep_options,
    usage_error,
    workers_of,
)


def _values(kind):
    return lambda text: tuple(kind(x) for x in text.split(",") if x)


def add_arguments(parser: argparse.ArgumentParser) -> None:
    from dsafe_agents.evaluation.trigger_calibration import PAPER, RECOVERABILITY, CalibrationConfig

    d = CalibrationConfig
    parser.add_argument("--out", type=Path, required=True, help="output folder")
    add_model_arguments(parser)
    parser.add_argument("--drivers", type=driver_list, default=d.drivers, metavar="SPEC[,SPEC...]",
                        help="comma-separated drivers of the validation drives")
    parser.add_argument("--episodes", type=int, default=d.episodes, help="track seeds per driver")
    parser.add_argument("--seed", type=int, default=d.seed, help="first validation track seed")
    parser.add_argument("--max-steps", type=int, default=d.max_steps, help="steps of a drive (10 Hz)")
    parser.add_argument("--lookaheads", type=_values(int), default=RECOVERABILITY.values,
                        help="lookaheads (steps) of the recoverability trigger's curve, the calibrated one")
    parser.add_argument("--thresholds", type=_values(float), default=PAPER.values,
                        help="eta values of the paper's risk trigger's curve ('' to skip it)")
    parser.add_argument("--false-takeover-budget", type=float, default=d.false_takeover_budget,
                        help="the largest false-takeover rate the chosen point may have")
    add_config_arguments(parser)
    add_sweep_arguments(parser, workers=d.workers)


def run(args: argparse.Namespace) -> int:
    from dsafe_agents.commands._common import write_config
    from dsafe_agents.evaluation import plots
    from dsafe_agents.evaluation.trigger_calibration import (
        PAPER,
        RECOVERABILITY,
        CalibrationConfig,
        calibrate,
        replace_values,
    )

    assist = resolve_config(args, "calibrate-trigger")
    curves = [replace_values(RECOVERABILITY, args.lookaheads)]
    if args.thresholds:
        curves.append(replace_values(PAPER, args.thresholds))
    try:
        cfg = CalibrationConfig(drivers=args.drivers, episodes=args.episodes, seed=args.seed,
                                max_steps=args.max_steps, curves=tuple(curves),
                                false_takeover_budget=args.false_takeover_budget,
                                workers=workers_of(args, "calibrate-trigger"), assist=assist)
    except ValueError as e:
        raise usage_error("calibrate-trigger", e) from e
    models = load_models(args, assist)
    options = sweep_options(args, "calibrate-trigger")
    path = write_config(args.out, cfg, "calibration_config.json")
    print(f"calibrating on {', '.join(cfg.drivers)}, track seeds {cfg.seed}..{cfg.seed + cfg.episodes - 1}, "
          f"{cfg.max_steps} steps each, {cfg.workers} worker(s); the configuration: {path}")
    doc = calibrate(cfg, models, args.out, options)
    print("| trigger | threshold | value | false takeovers | prevented | announced >= 0.5 s | lead, median (s) |")
    print("|---|---|---|---|---|---|---|")
    for r in doc["rows"]:
        lead = "–" if r["lead_median_s"] is None else f"{r['lead_median_s']:.1f}"
        print(f"| {r['curve']} | {r['parameter']} | {r['value']} | {r['false_takeovers']}/{r['fine']} | "
              f"{r['prevented']}/{r['needed']} | {r['announced_in_time']}/{r['needed']} | {lead} |")
    c = doc["chosen"]
    print(f"chosen: {c['curve']} {c['parameter']} = {c['value']}")
    print(f"wrote {plots.plot_tradeoff(doc['rows'], c, args.out)}")
    print(f"wrote {args.out / 'trigger.json'} and {args.out / 'config.json'}")
    return 0
