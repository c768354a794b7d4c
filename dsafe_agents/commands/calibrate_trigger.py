"""Choose the risk trigger's horizon, threshold, persistence, warm-up, margin and inaction check from drives.

Drives D_eval's presets and the expert unassisted on validation track seeds
(disjoint from the datasets' and the benchmark's), records the certificate of
every evaluator sample and of the held command at every replan for every
horizon, and replays the grid of trigger
settings on those traces (``dsafe_agents/evaluation/trigger_calibration.py``).
Writes to ``--out``: ``drives.npz`` (the traces; reused by a later run with the
same drive settings), ``trigger.json`` (the chosen setting, its scores, the
config), ``grid.csv`` (every setting) and ``trigger_calibration.png``.
"""

from __future__ import annotations

import argparse
from pathlib import Path


def _ints(s: str) -> tuple[int, ...]:
    return tuple(int(x) for x in s.split(",") if x)


def _floats(s: str) -> tuple[float, ...]:
    return tuple(float(x) for x in s.split(",") if x)


def add_arguments(parser: argparse.ArgumentParser) -> None:
    from dsafe_agents.evaluation.trigger_calibration import OBJECTIVES, CalibrationConfig

    d = CalibrationConfig()
    parser.add_argument("--out", type=Path, required=True, help="output folder")
    parser.add_argument("--evaluator", type=Path, default=None, help="evaluator checkpoint (default: shipped)")
    parser.add_argument("--dynamics", type=Path, default=None, help="fitted surrogate JSON (default: shipped)")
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
    parser.add_argument("--sampler-steps", type=int, default=d.sampler_steps,
                        help="strided evaluator steps (0: the full chain)")
    parser.add_argument("--t-exec", type=int, default=d.t_exec,
                        help="steps between replans of the drives (the wrapper's t_exec the trigger is for)")
    parser.add_argument("--workers", type=int, default=d.workers, help="worker processes")
    parser.add_argument("--objective", choices=list(OBJECTIVES), default=d.objective,
                        help="what the chosen setting maximises (see the module docs)")
    parser.add_argument("--no-progress", action="store_true", help="no progress bar")


def _drive_key(cfg) -> dict:
    keys = ("drivers", "episodes", "seed", "max_steps", "num_samples", "sampler_steps", "t_exec")
    return {k: getattr(cfg, k) for k in keys} | {"max_horizon": max(cfg.horizons), "record": 2}


def run(args: argparse.Namespace) -> int:
    import csv
    import json
    import os
    import time

    import numpy as np

    from dsafe_agents.commands.benchmark import _models
    from dsafe_agents.evaluation import plots
    from dsafe_agents.evaluation.trigger_calibration import (
        TRIGGER_FIELDS,
        CalibrationConfig,
        grid_search,
        record_drives,
    )

    try:
        cfg = CalibrationConfig(
            drivers=tuple(s for s in args.drivers.split(",") if s), episodes=args.episodes, seed=args.seed,
            max_steps=args.max_steps, horizons=args.horizons, thresholds=args.thresholds,
            consecutive=args.consecutive, warmups=args.warmups, margins=args.margins,
            inaction={"both": (False, True), "on": (True,), "off": (False,)}[args.inaction],
            min_lead=args.min_lead, max_lead=args.max_lead,
            sampler_steps=args.sampler_steps or None, t_exec=args.t_exec, workers=args.workers,
            objective=args.objective,
        )
    except ValueError as e:
        raise SystemExit(f"dsafe calibrate-trigger: {e}") from e
    # the drives score only the evaluator's plans; the wrapper around them needs some copilot: the shipped one
    models = _models(argparse.Namespace(evaluator=args.evaluator, copilot=None, dynamics=args.dynamics))
    args.out.mkdir(parents=True, exist_ok=True)
    print(f"config: {json.dumps(cfg.to_dict())}")
    cache = args.out / "drives.npz"
    key = json.dumps(_drive_key(cfg) | {"horizons": list(cfg.horizons)})
    drives = None
    if cache.exists():
        z = np.load(cache, allow_pickle=False)
        if str(z["key"]) == key:
            meta = json.loads(str(z["meta"]))
            drives = [{**m, "steps": z[f"steps_{i}"], "minv": z[f"minv_{i}"], "held": z[f"held_{i}"]}
                      for i, m in enumerate(meta)]
            print(f"reusing the {len(drives)} drives of {cache}")
    t0 = time.perf_counter()
    if drives is None:
        drives = record_drives(cfg, models, progress=not args.no_progress)
        arrays = {f"steps_{i}": d["steps"] for i, d in enumerate(drives)}
        arrays |= {f"minv_{i}": d["minv"] for i, d in enumerate(drives)}
        arrays |= {f"held_{i}": d["held"] for i, d in enumerate(drives)}
        meta = [{k: d[k] for k in ("driver", "seed", "failure")} for d in drives]
        tmp = cache.with_name("drives.tmp.npz")
        np.savez_compressed(tmp, key=np.array(key), meta=np.array(json.dumps(meta)), **arrays)
        os.replace(tmp, cache)
    wall = time.perf_counter() - t0
    rows = grid_search(drives, cfg)
    best = rows[0]
    with open(args.out / "grid.csv", "w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=list(best))
        w.writeheader()
        w.writerows(rows)
    paper = next((r for r in rows if r["risk_horizon"] == max(cfg.horizons) and r["risk_threshold"] == 0.5
                  and r["trigger_replans"] == 1 and r["warmup_steps"] == 0 and r["risk_margin"] == 0
                  and not r["risk_inaction"]), None)
    setting = {k: best[k] for k in TRIGGER_FIELDS}
    doc = {"setting": setting, "scores": best, "paper_setting_scores": paper, "config": cfg.to_dict(),
           "drives": [{k: d[k] for k in ("driver", "seed", "failure")} for d in drives],
           "drive_wall_s": round(wall, 1)}
    tmp = args.out / "trigger.tmp.json"
    tmp.write_text(json.dumps(doc, indent=1))
    os.replace(tmp, args.out / "trigger.json")
    fails = sum(d["failure"] is not None for d in drives)
    print(f"{len(drives)} validation drives, {fails} with a failure ({wall:.0f} s of drives)")
    print("| horizon | eta | consecutive | warm-up | margin | inaction | timely | early | late | missed | false alarms "
          "| J | lead (s) |")
    print("|---|---|---|---|---|---|---|---|---|---|---|---|---|")
    for r in ([paper] if paper else []) + rows[:8]:
        lead = "–" if r["lead_mean_s"] is None else f"{r['lead_mean_s']:.1f}"
        print(f"| {r['risk_horizon']} | {r['risk_threshold']} | {r['trigger_replans']} | {r['warmup_steps']} | "
              f"{r['risk_margin']} | {'on' if r['risk_inaction'] else 'off'} | "
              f"{r['timely']}/{r['failing']} | {r['early']} | {r['late']} | {r['missed']} | "
              f"{r['alarm']}/{r['safe']} | {r['J']:.2f} | {lead} |")
    print(f"(first row: the paper's setting) chosen: {setting}")
    print(f"wrote {plots.plot_trigger_calibration(rows, cfg, args.out)}")
    print(f"wrote {args.out / 'trigger.json'}")
    return 0
