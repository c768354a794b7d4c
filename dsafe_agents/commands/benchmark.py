"""Shared autonomy on whole drives (the primary table), then the handover comparison (Table III), and figures.

1. Every driver of ``--drivers`` drives ``--episodes`` track seeds for ``--max-steps`` steps, alone and
   assisted (``dsafe_agents/evaluation/drives.py``): failures prevented and introduced, false takeovers,
   the copilot's share of the drives that never needed it, lead time, progress. Written to ``--out`` as
   ``drives.json`` / ``drives.csv`` / ``drives.md`` and the resolved ``drives_config.json``.
2. Table III: each handover method on the episodes of the human presets of ``--handover-drivers`` whose
   trigger fired, each episode at most ``--handover-max-steps`` steps (``dsafe_agents/evaluation/report.py``):
   ``records.json`` / ``records.csv``, ``table_iii.md``, ``trigger.md``, ``paper_window.md``, ``config.json``
   and, unless ``--no-figures``, ``rho_sweep.png``, ``unsafe_vs_rho.png``, ``rho_min_tradeoff.png``,
   ``command_traces.png`` and ``handover.gif``.
3. With ``--start-states N``: the copilot alone (``copilot_only``) from N off-nominal standstill starts
   (``dsafe_agents/evaluation/start_states.py``): drive-offs, failures and stalls, per kind of start.
   Written as ``start_states.json`` / ``start_states.md`` and ``start_states_config.json``.

The shared-autonomy settings come from ``--config`` and ``--set`` (e.g. ``--set trigger.kind=risk``).
"""

from __future__ import annotations

import argparse
from pathlib import Path
from typing import Any

from dsafe_agents.commands._common import (
    add_config_arguments,
    add_model_arguments,
    add_sweep_arguments,
    driver_list,
    human_presets,
    human_specs,
    load_models,
    resolve_config,
    sweep_options,
    usage_error,
    workers_of,
    write_config,
)


def _floats(text: str) -> tuple[float, ...]:
    return tuple(float(x) for x in text.split(",") if x)


def add_arguments(parser: argparse.ArgumentParser) -> None:
    from dsafe_agents.evaluation.benchmark import BenchmarkConfig as Handovers
    from dsafe_agents.evaluation.drives import DrivesConfig as Drives
    from dsafe_agents.evaluation.report import FigureOptions as Figures

    parser.add_argument("--episodes", type=int, default=Drives.episodes,
                        help="track seeds per driver of the primary table and per human preset of Table III")
    parser.add_argument("--drivers", type=driver_list, default=Drives.drivers, metavar="SPEC[,SPEC...]",
                        help="comma-separated drivers of the primary table ('' to skip it)")
    parser.add_argument("--max-steps", type=int, default=Drives.max_steps,
                        help="steps of a drive of the primary table (10 Hz)")
    parser.add_argument("--handover-drivers", type=driver_list, default=human_specs(Handovers.humans),
                        metavar="human:PRESET[,...]", help="comma-separated human presets of Table III ('' to skip it)")
    parser.add_argument("--handover-max-steps", type=int, default=Handovers.max_steps,
                        help="step limit of an episode of Table III (10 Hz)")
    parser.add_argument("--methods", default="all", help="comma-separated methods, or 'all' (the four handovers)")
    parser.add_argument("--out", type=Path, default=Path("outputs/handover"), help="output folder")
    add_model_arguments(parser)
    parser.add_argument("--seed", type=int, default=Drives.seed, help="first track seed (unseen in training)")
    parser.add_argument("--forced-lead", type=float, default=None,
                        help="hand over this many seconds before the unassisted failure, risk trigger off "
                             "(episodes whose human never fails are skipped)")
    add_config_arguments(parser)
    add_sweep_arguments(parser, workers=Drives.workers)
    parser.add_argument("--no-figures", action="store_true", help="skip the rho sweeps, traces and GIF")
    parser.add_argument("--sweep-triggers", type=int, default=Figures.sweep_triggers,
                        help="trigger situations replanned in the sweeps")
    parser.add_argument("--rho-min-values", type=_floats, default=Figures.rho_min_values,
                        help="comma-separated rho_min values of the trade-off figure ('' to skip)")
    parser.add_argument("--rho-min-episodes", type=int, default=Figures.rho_min_episodes,
                        help="track seeds per human for each rho_min value of the trade-off figure")
    parser.add_argument("--start-states", type=int, default=0, metavar="N",
                        help="after the other parts, the copilot alone from N off-nominal standstill starts "
                             "(0: skip)")


def run(args: argparse.Namespace) -> int:
    from dsafe_agents.controller import HANDOVER_METHODS
    from dsafe_agents.evaluation.benchmark import BenchmarkConfig
    from dsafe_agents.evaluation.drives import DrivesConfig
    from dsafe_agents.evaluation.report import FigureOptions
    from dsafe_agents.evaluation.start_states import StartStatesConfig
    from dsafe_agents.executors.store import StoreMismatchError

    assist = resolve_config(args, "benchmark")
    methods = HANDOVER_METHODS if args.methods == "all" else tuple(m for m in args.methods.split(",") if m)
    workers = workers_of(args, "benchmark")
    try:  # a bad flag is reported by name before anything runs or is written
        humans = human_presets(args.handover_drivers, "--handover-drivers")
        drives = DrivesConfig(drivers=args.drivers, episodes=args.episodes, seed=args.seed, max_steps=args.max_steps,
                              workers=workers, assist=assist) if args.drivers else None
        cfg = BenchmarkConfig(
            episodes=args.episodes, humans=humans, methods=methods, seed=args.seed, max_steps=args.handover_max_steps,
            workers=workers, assist=assist, forced_lead=args.forced_lead,
        ) if humans else None
        figures = FigureOptions(sweep_triggers=args.sweep_triggers, rho_min_values=args.rho_min_values,
                                rho_min_episodes=args.rho_min_episodes)
        if args.start_states < 0:
            raise ValueError(f"--start-states must be an integer >= 0 (0: skip), got {args.start_states}")
        starts = StartStatesConfig(starts=args.start_states, workers=workers,
                                   assist=assist) if args.start_states else None
    except ValueError as e:
        raise usage_error("benchmark", e) from e
    models = load_models(args, assist)
    try:
        _run(args, drives, cfg, models, figures)
        if starts is not None:
            start_states(args, starts, models)
    except StoreMismatchError as e:
        raise usage_error("benchmark", f"{e}; use another --out, or --fresh to start over") from e
    configs = write_configs(args.out, drives, cfg, starts)
    print(f"\nwrote {args.out}; the resolved configuration of each part: {', '.join(map(str, configs))}")
    return 0


def write_configs(out: Path, drives: Any, handovers: Any, starts: Any) -> list[Path]:
    """Write the resolved configuration of each part that ran (``drives_config.json``, ``start_states_config.json``;
    Table III's report has written its ``config.json``) and return the paths of all three."""
    paths = [write_config(out, drives, "drives_config.json")] if drives is not None else []
    paths += [out / "config.json"] if handovers is not None else []
    return paths + ([write_config(out, starts, "start_states_config.json")] if starts is not None else [])


def _seeds(seed: int, episodes: int) -> str:
    return f"track seeds {seed}..{seed + episodes - 1}"


def _run(args: argparse.Namespace, drives, cfg, models, figures) -> None:
    import time

    from dsafe_agents.evaluation.alerts import alert_curve
    from dsafe_agents.evaluation.drives import run_drives, write_drives_report
    from dsafe_agents.evaluation.plots import plot_alert_curve

    if drives is not None:
        print(f"drives: {', '.join(drives.drivers)} on {_seeds(drives.seed, drives.episodes)}, "
              f"{drives.max_steps} steps each, {drives.workers} worker(s)")
        t0 = time.perf_counter()
        records = run_drives(drives, models, sweep_options(args, "benchmark", "drives"))
        table = write_drives_report(args.out, records, drives, time.perf_counter() - t0)
        print("\nShared autonomy on whole drives, each against the same driver alone:\n" + table)
        if figures:
            alert = drives.assist.alert
            points = alert_curve(records, hold=alert.hold)
            plot_alert_curve(points, level=alert.level, path=args.out / "alert_curve.png")
    if cfg is not None:
        handovers(args, cfg, models, figures)


def handovers(args: argparse.Namespace, cfg, models, figures) -> None:
    """Table III over the triggered handovers, the trigger analysis and the figures."""
    import time

    from dsafe_agents.evaluation.benchmark import run_benchmark
    from dsafe_agents.evaluation.report import write_figures, write_report

    forced = f", handed over {cfg.forced_lead} s before the unassisted failure" if cfg.forced_lead else ""
    print(f"handovers: {', '.join(cfg.methods)} for {', '.join(human_specs(cfg.humans))} on "
          f"{_seeds(cfg.seed, cfg.episodes)}, at most {cfg.max_steps} steps each{forced}, {cfg.workers} worker(s)")
    t0 = time.perf_counter()
    result = run_benchmark(cfg, models, sweep_options(args, "benchmark", "handovers"))
    wall = time.perf_counter() - t0
    tables = write_report(args.out, result, cfg, wall)
    print("\nTable III (triggered handover episodes):\n" + tables["table_iii"])
    print("\nTrigger against the unassisted counterfactual:\n" + tables["trigger"])
    print("\nJerk and fidelity over the paper's window as written (a hard switch's is its switch step):\n"
          + tables["paper_window"])
    if not args.no_figures:
        for path in write_figures(args.out, cfg, models, result, figures):
            print(f"wrote {path}")


def start_states(args: argparse.Namespace, config, models) -> None:
    """The copilot alone from off-nominal standstill starts: its table, printed and written."""
    import time

    from dsafe_agents.evaluation.start_states import run_start_states, write_start_states_report

    print(f"start states: {config.starts} starts on {_seeds(config.seed, config.track_seeds)}, {config.steps} "
          f"steps each, {config.workers} worker(s)")
    t0 = time.perf_counter()
    records = run_start_states(config, models, sweep_options(args, "benchmark", "start_states"))
    table = write_start_states_report(args.out, records, config, time.perf_counter() - t0)
    print("\nThe copilot alone from off-nominal standstill starts:\n" + table)
