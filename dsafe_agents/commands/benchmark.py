"""Run the headless handover benchmark (Table III), the trigger analysis, the rho sweeps, command traces and a video.

Writes to ``--out``: ``records.json`` / ``records.csv`` (one row per episode),
``table_iii.md``, ``trigger.md``, ``paper_window.md`` (jerk and fidelity over the paper's
window as written), ``config.json``, and unless disabled the
figures ``rho_sweep.png``, ``unsafe_vs_rho.png``, ``rho_min_tradeoff.png``,
``command_traces.png`` and the GIF ``handover.gif``.
"""

from __future__ import annotations

import argparse
from pathlib import Path

# SharedAutonomyConfig fields with a flag of their own: (field, type, help; ``{default}`` is the config's default)
ASSIST_FLAGS: tuple[tuple[str, type, str], ...] = (
    ("rho_min", float, "rho_min of the ramp (default {default})"),
    ("ramp_replans", int, "replans from rho_min to 1 (default {default})"),
    ("risk_horizon", int, "steps of each intent plan the risk score checks (0: the whole plan, the paper)"),
    ("trigger_replans", int, "consecutive risky replans before a trigger"),
    ("warmup_steps", int, "no trigger during the first steps"),
    ("risk_threshold", float, "eta"),
    ("risk_margin", float, "world units inside the boundary at which an intent plan already counts as unsafe"),
    ("plan_candidates", int, "guided copilot plans per replan, the kept one passes the horizon certificate "
                             "(default {default})"),
    ("certificate_margin", float, "world units a kept copilot plan's rollout must stay inside the safe set "
                                  "(default {default})"),
    ("plan_continuity", float, "weight of the jump from the last executed action in the choice among safe copilot "
                               "plans (default {default})"),
    ("plan_choice_decay", float, "weight decay per step of a candidate's distance to the human plan in the choice "
                                 "(default {default}: the mean)"),
    ("anchor_fade", int, "steps over which the human plan's anchoring on the command fades (default {default})"),
    ("t_exec", int, "steps between replanning instants (default {default})"),
)


def add_arguments(parser: argparse.ArgumentParser) -> None:
    from dsafe_agents.wrapper import SharedAutonomyConfig

    d = SharedAutonomyConfig()
    parser.add_argument("--episodes", type=int, default=100, help="track seeds per human preset")
    parser.add_argument("--humans", default="distracted,aggressive,novice", help="comma-separated human presets")
    parser.add_argument("--methods", default="all", help="comma-separated methods, or 'all' (the four handovers)")
    parser.add_argument("--out", type=Path, default=Path("outputs/handover"), help="output folder")
    parser.add_argument("--evaluator", type=Path, default=None, help="evaluator checkpoint (default: shipped)")
    parser.add_argument("--copilot", type=Path, default=None, help="copilot checkpoint (default: shipped)")
    parser.add_argument("--dynamics", type=Path, default=None, help="fitted surrogate JSON (default: shipped)")
    parser.add_argument("--seed", type=int, default=100_000, help="first track seed (unseen in training)")
    parser.add_argument("--max-steps", type=int, default=600, help="step limit per episode (10 Hz)")
    parser.add_argument("--workers", type=int, default=2, help="worker processes")
    parser.add_argument("--sampler-steps", type=int, default=d.sampler_steps,
                        help=f"strided reverse steps per plan (default {d.sampler_steps}; 0: the full K-step chain)")
    parser.add_argument("--trigger", type=Path, default=None,
                        help="trigger.json of `dsafe calibrate-trigger`: its horizon, eta, persistence and warm-up")
    parser.add_argument("--risk-inaction", choices=["on", "off"], default=None,
                        help="also score the human's command held over the risk horizon")
    for name, kind, text in ASSIST_FLAGS:  # unset: the --trigger setting, else SharedAutonomyConfig's default
        parser.add_argument("--" + name.replace("_", "-"), type=kind, default=None,
                            help=text.format(default=getattr(d, name)))
    parser.add_argument("--no-escalate", action="store_true",
                        help="diffusion_safe: never raise rho above the ramp when the certificate rejects the plan")
    parser.add_argument("--human-fallback", action="store_true",
                        help="diffusion_safe: keep the human-intent plan when no copilot plan passes the certificate "
                             "and it is safer than all of them")
    parser.add_argument("--forced-lead", type=float, default=None,
                        help="hand over this many seconds before the unassisted failure, risk trigger off "
                             "(episodes whose human never fails are skipped)")
    parser.add_argument("--no-anchor", action="store_true",
                        help="hand over from the evaluator's sample as is, not anchored on the human's command")
    parser.add_argument("--guidance-scale", type=float, default=0.2, help="lambda_0 of the guidance")
    parser.add_argument("--no-figures", action="store_true", help="skip the rho sweeps, traces and video")
    parser.add_argument("--sweep-triggers", type=int, default=12, help="trigger situations replanned in the sweeps")
    parser.add_argument("--rho-min-values", default="0.1,0.3,0.5,0.7,1.0",
                        help="rho_min values of the trade-off figure ('' to skip)")
    parser.add_argument("--rho-min-episodes", type=int, default=4,
                        help="track seeds per human for each rho_min value of the trade-off figure")
    parser.add_argument("--guidance-raw", action="store_true",
                        help="the literal Eq. 12 step instead of the per-plan normalised gradient (docs/guidance.md)")
    parser.add_argument("--guidance-cost", choices=["sum", "hinge"], default="sum", help="safety cost of the guidance")
    parser.add_argument("--guidance-smoothness", type=float, default=None,
                        help="weight of the plan-smoothness term of the guidance, in [0, 0.2) (default: the "
                             "wrapper's, 0.15; 0: the paper's Eq. 12 alone)")
    parser.add_argument("--guidance-continuation", type=float, default=None,
                        help="weight of the smoothness term's first step, from the action executed last (>= 0; "
                             "default 1: the same as the plan's own steps; docs/guidance.md)")


def assist_overrides(args: argparse.Namespace) -> dict:
    """Trigger and ramp settings: explicit flags over ``--trigger``'s calibrated setting over the defaults."""
    from dsafe_agents.evaluation.trigger_calibration import load_trigger

    out: dict = {}
    if getattr(args, "trigger", None) is not None:
        try:
            out.update(load_trigger(args.trigger)["setting"])
        except ValueError as e:
            raise SystemExit(f"--trigger {e}") from e
    for name, _, _ in ASSIST_FLAGS:
        v = getattr(args, name, None)
        if v is not None:
            out[name] = v
    if getattr(args, "risk_inaction", None) is not None:
        out["risk_inaction"] = args.risk_inaction == "on"
    if getattr(args, "no_escalate", False):
        out["escalate_rho"] = False
    if getattr(args, "human_fallback", False):
        out["human_fallback"] = True
    if out.get("risk_horizon") == 0:
        out["risk_horizon"] = None  # 0 on the command line: the whole plan
    return out


def _models(args: argparse.Namespace):
    from dsafe_agents.copilot import Copilot
    from dsafe_agents.dynamics import BicycleModel
    from dsafe_agents.evaluator import Evaluator
    from dsafe_agents.wrapper import load_default_models

    if args.evaluator is None or args.copilot is None:
        ev, cp, dyn = load_default_models()
    else:
        ev, cp, dyn = None, None, None
    ev = Evaluator.load(args.evaluator) if args.evaluator else ev
    cp = Copilot.load(args.copilot) if args.copilot else cp
    dyn = BicycleModel.load(args.dynamics) if args.dynamics else (dyn or BicycleModel.default())
    return ev, cp, dyn


def run(args: argparse.Namespace) -> int:
    import csv
    import json
    import platform
    import time

    from dsafe_agents.evaluation.benchmark import (
        HANDOVER_METHODS,
        BenchmarkConfig,
        paper_window_table,
        run_benchmark,
        table_iii,
        trigger_table,
    )
    from dsafe_agents.guidance import GuidanceConfig
    from dsafe_agents.wrapper import HANDOVER_SMOOTHNESS, SharedAutonomyConfig

    methods = HANDOVER_METHODS if args.methods == "all" else tuple(m for m in args.methods.split(",") if m)
    try:  # a bad flag is reported by name before anything runs or is written
        assist = SharedAutonomyConfig(
            sampler_steps=args.sampler_steps or None, anchor_human_plan=not args.no_anchor,
            guidance=GuidanceConfig(scale=args.guidance_scale, cost=args.guidance_cost,
                                    normalize=not args.guidance_raw,
                                    smoothness=HANDOVER_SMOOTHNESS if args.guidance_smoothness is None
                                    else args.guidance_smoothness,
                                    **({} if args.guidance_continuation is None
                                       else {"continuation": args.guidance_continuation})),
            **assist_overrides(args),
        )
        cfg = BenchmarkConfig(
            episodes=args.episodes, humans=tuple(h for h in args.humans.split(",") if h), methods=methods,
            seed=args.seed, max_steps=args.max_steps, workers=args.workers, assist=assist,
            forced_lead=args.forced_lead,
        )
    except ValueError as e:
        raise SystemExit(f"dsafe benchmark: {e}") from e
    models = _models(args)
    args.out.mkdir(parents=True, exist_ok=True)
    print(f"config: {json.dumps(cfg.to_dict(), default=str)}")
    t0 = time.perf_counter()
    res = run_benchmark(cfg, models)
    wall = time.perf_counter() - t0
    records = res["records"]
    (args.out / "records.json").write_text(json.dumps(records, indent=1, default=float))
    keys = sorted({k for r in records for k in r})
    with open(args.out / "records.csv", "w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=keys)
        w.writeheader()
        w.writerows(records)
    machine = f"{platform.machine()}, {cfg.workers} worker process(es) with 1 torch thread each"
    forced = f" --forced-lead {cfg.forced_lead}" if cfg.forced_lead is not None else ""
    header = (f"`dsafe benchmark --episodes {cfg.episodes} --humans {','.join(cfg.humans)} --methods {args.methods}"
              f"{forced}`"
              f" — seeds {cfg.seed}..{cfg.seed + cfg.episodes - 1}, {machine}, {wall / 60:.1f} min\n\n")
    t3, tt, pw = table_iii(records, methods), trigger_table(records, methods), paper_window_table(records, methods)
    (args.out / "table_iii.md").write_text(header + t3 + "\n")
    (args.out / "trigger.md").write_text(header + tt + "\n")
    (args.out / "paper_window.md").write_text(header + pw + "\n")
    (args.out / "config.json").write_text(json.dumps(cfg.to_dict(), indent=1, default=str))
    print("\nTable III (triggered handover episodes):\n" + t3)
    print("\nTrigger against the unassisted counterfactual:\n" + tt)
    print("\nJerk and fidelity over the paper's window as written (a hard switch's is its switch step):\n" + pw)
    if not args.no_figures:
        _figures(args, cfg, models, records, res["contexts"])
    print(f"\nwrote {args.out} in {wall / 60:.1f} min of episodes")
    return 0


def _figures(args, cfg, models, records, contexts) -> None:
    """The sweeps, the ρ_min trade-off, the command traces and the GIF."""
    import dataclasses

    import numpy as np

    from dsafe_agents.evaluation import plots
    from dsafe_agents.evaluation.benchmark import assisted_episode, run_benchmark

    ctx = [c for c in contexts if c["method"] == "diffusion_safe"][: args.sweep_triggers]
    if ctx:
        rhos = np.linspace(0.0, 1.0, 6)
        sweep = plots.rho_sweep(ctx, models, rhos, cfg.assist.guidance, sampler_steps=cfg.assist.sampler_steps,
                                env_kwargs=cfg.env_kwargs)
        for p in plots.plot_rho_sweep(rhos, sweep, args.out):
            print(f"wrote {p}")
    values = [float(v) for v in args.rho_min_values.split(",") if v]
    triggered = [r for r in records if r["method"] == "diffusion_safe" and r["triggered"]]
    if values and triggered:
        rows = []
        sub = dataclasses.replace(cfg, episodes=max(1, min(cfg.episodes, args.rho_min_episodes)),
                                  methods=("diffusion_safe",))
        for v in values:
            assist = dataclasses.replace(cfg.assist, rho_min=v)
            recs = run_benchmark(dataclasses.replace(sub, assist=assist), models, progress=False)["records"]
            trig = [r for r in recs if r["triggered"]]
            if trig:
                rows.append({"rho_min": v, "jerk": float(np.mean([r["jerk"] for r in trig])),
                             "unsafe": float(np.mean([not r["success"] for r in trig])), "n": len(trig)})
        if rows:
            print(f"wrote {plots.plot_rho_min(rows, args.out)}  ({rows})")
    pairs = {(r["human"], r["seed"]) for r in records if r["method"] == "diffusion_safe" and r["triggered"]}
    pairs &= {(r["human"], r["seed"]) for r in records if r["method"] == "simple_blend" and r["triggered"]}
    if pairs:
        human, seed = sorted(pairs)[0]
        traces = {}
        for m in ("diffusion_safe", "simple_blend"):
            res = assisted_episode(m, human, seed, models, cfg, render=(m == "diffusion_safe"))
            rec = res["record"]
            traces[m] = {"executed": res["trace"]["executed"], "human": res["trace"]["human"],
                         "window": (rec["trigger_step"], rec["window_end"])}
            if m == "diffusion_safe":
                s, e = rec["trigger_step"], rec["window_end"]
                frames = res["frames"][max(0, s - 20): e + 25]
                print(f"wrote {plots.write_gif(frames, args.out / 'handover.gif')}")
        print(f"wrote {plots.plot_command_traces(traces, args.out, f'human:{human}, seed {seed}')}")
