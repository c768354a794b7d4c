"""Evaluate a trained evaluator (minADE-K / minAOE-K) or copilot (rollout collision / off-road rates) (Sec. IV-A).

``dsafe eval evaluator --checkpoint runs/evaluator/evaluator.pt --data data/eval.zarr`` samples K = 15
intent plans per test window of the held-out episodes, rolls each out through the kinematic surrogate from
the window's current state and reports minADE-K (world units) and minAOE-K (rad) against the recorded
future poses, with the sampling time. ``dsafe eval copilot --checkpoint runs/copilot/copilot.pt --data
data/copilot.zarr`` samples copilot plans on the held-out episodes' windows, rolls them out on the
episode's own track (rebuilt from its seed) and reports the collision and off-road rates of Eq. 14. Both
print the same figures for the recorded future actions as a reference. The metrics are those of
``dsafe_agents/evaluation/component_metrics.py``, the ones ``dsafe ablate`` tabulates.
"""

from __future__ import annotations

import argparse
import math
from pathlib import Path

from dsafe_agents.commands._common import add_subcommand, add_threads_argument, threads_of, usage_error

DESCRIPTIONS = {
    "evaluator": "Samples K intent plans per test window of --data's held-out episodes, rolls them out through the "
                 "kinematic surrogate and prints minADE-K (world units) and minAOE-K (rad) against the recorded "
                 "future poses, with the sampling time.",
    "copilot": "Samples copilot plans on the test windows of --data's held-out episodes, rolls them out on each "
               "episode's own track and prints the collision and off-road rates of Eq. 14; --f1-tracks adds the "
               "F1 trials of unsafe-plan detection in the simulator.",
}


def add_arguments(parser: argparse.ArgumentParser) -> None:
    from dsafe_agents.evaluation.component_report import SAMPLES
    from dsafe_agents.evaluation.component_report import ComponentEvalJob as Job

    sub = parser.add_subparsers(dest="model", metavar="MODEL", required=True)
    for kind in ("evaluator", "copilot"):
        p = add_subcommand(sub, parser, kind, f"metrics of a trained {kind}", DESCRIPTIONS[kind])
        p.add_argument("--checkpoint", type=Path, required=True, help=f"{kind}.pt from `dsafe train {kind}`")
        p.add_argument("--data", type=Path, required=True, help="demonstration store with the test episodes")
        p.add_argument("--episodes", default=Job.episodes,
                       help="'val' (the checkpoint's held-out episodes of this store), 'all', or indices '0,3,7'")
        p.add_argument("--samples", type=int, default=SAMPLES[kind], help="samples per window (K)")
        p.add_argument("--windows", type=int, default=Job.windows,
                       help="test windows (evenly spaced over the episodes)")
        p.add_argument("--batch-size", type=int, default=Job.batch, help="windows sampled together")
        p.add_argument("--dynamics", type=Path, default=None, help="bicycle-model JSON (default: the shipped one)")
        p.add_argument("--seed", type=int, default=Job.seed, help="sampling seed")
        add_threads_argument(p)
        p.add_argument("--latent-cache", type=Path, default=Job.latent_cache, help="latent cache folder")
        p.add_argument("--out", type=Path, default=None,
                       help="write eval_<role>.json and a figure of sampled plans here")
        if kind == "copilot":
            p.add_argument("--f1-tracks", type=int, default=Job.f1_tracks,
                           help="also run the F1 trials on this many tracks (episodes) of --f1-data (0: skip)")
            p.add_argument("--f1-trials", type=int, default=Job.f1_trials, help="trials per track")
            p.add_argument("--f1-data", type=Path, default=None, help="human store for the trials (default: --data)")
            p.add_argument("--guided", action="store_true", help="F1 trials with safety-guided plans (diffusion)")
        p.add_argument("--no-progress", action="store_true", help="no progress bar")


def _pct(x: float) -> str:
    return "-" if math.isnan(x) else f"{x:.1%}"


def _alarms(m: dict, prefix: str) -> str:
    """``false alarms / recall`` of the entry ``prefix`` of a forecast-safety record."""
    return f"{_pct(m[prefix + 'false_alarms'])} / {_pct(m[prefix + 'alarm_recall'])}"


def _print_evaluator(m: dict, args: argparse.Namespace) -> None:
    k = args.samples
    print(f"evaluator {args.checkpoint} on {m['windows']} windows of {len(m['episodes'])} episodes of {args.data}")
    print(f"minADE-{k}: {m['minADE_K']:.3f} ± {m['minADE_K_std']:.3f} world units (± over tracks; horizon "
          f"{m['t_pred']} steps)")
    print(f"minAOE-{k}: {m['minAOE_K']:.3f} ± {m['minAOE_K_std']:.3f} rad")
    print(f"reference, the recorded future actions through the same surrogate: ADE {m['recorded_actions_ADE']:.3f}, "
          f"AOE {m['recorded_actions_AOE']:.3f} rad")
    print(f"reference, holding the last human action: ADE {m['hold_last_action_ADE']:.3f}, "
          f"AOE {m['hold_last_action_AOE']:.3f} rad")
    print(f"against the recorded actions' own surrogate rollout (the evaluator's error alone): minADE-{k} "
          f"{m['minADE_K_vs_recorded_rollout']:.3f}, minAOE-{k} {m['minAOE_K_vs_recorded_rollout']:.3f} rad")
    print(f"forecast safety over {m['alert_horizon']} steps, {m['safe_windows']} windows whose recorded future stays "
          f"safe and {m['unsafe_windows']} whose does not (-: no such window): {_pct(m['forecast_exits_safe'])} of "
          f"the forecasts of a safe window leave the safe set; false alarms / recall (alarmed: most forecasts leave) "
          f"{_alarms(m, '')}; holding the last action {_alarms(m, 'hold_last_action_')}; the recorded actions "
          f"{_alarms(m, 'recorded_actions_')}")
    by = m.get("by_driver", {})
    if by:
        print("false alarms / recall by driver: " + ", ".join(f"{d} {_alarms(v, '')}" for d, v in by.items()))
    print(f"sampling time for one window x {k} samples ({m['threads']} thread(s)): {m['sample_time_s'] * 1e3:.1f} ms")


def _print_copilot(m: dict, args: argparse.Namespace) -> None:
    print(f"copilot {args.checkpoint} on {m['windows']} windows of {len(m['episodes'])} episodes of {args.data}, "
          f"{args.samples} plans each ({m['rollouts']} rollouts through the surrogate)")
    print(f"collision rate {m['collision_rate']:.3f}, off-road rate {m['off_road_rate']:.3f} (Eq. 14)")
    print(f"reference, the recorded expert actions through the same surrogate: collision "
          f"{m['recorded_collision_rate']:.3f}, off-road {m['recorded_off_road_rate']:.3f}")
    print(f"sampling time for one window x {args.samples} plans ({m['threads']} thread(s)): "
          f"{m['sample_time_s'] * 1e3:.1f} ms")
    t = m.get("f1_trials")
    if t:
        print(f"F1 of unsafe-plan detection on {t['tracks']} tracks x {args.f1_trials} trials "
              f"({'guided' if args.guided else 'unguided'} plans executed in the simulator): F1 {t['f1']:.3f} "
              f"(precision {t['precision']:.3f}, recall {t['recall']:.3f}); executed collision "
              f"{t['collision_rate']:.3f} ± {t['collision_rate_std']:.3f}, off-road "
              f"{t['off_road_rate']:.3f} ± {t['off_road_rate_std']:.3f} over tracks")


def run(args: argparse.Namespace) -> int:
    import torch

    from dsafe_agents.evaluation.component_report import ComponentEvalJob, evaluate_component

    torch.set_num_threads(threads_of(args, "eval"))
    f1 = {"f1_tracks": args.f1_tracks, "f1_trials": args.f1_trials, "f1_data": args.f1_data, "guided": args.guided} \
        if args.model == "copilot" else {}
    try:
        job = ComponentEvalJob(role=args.model, checkpoint=args.checkpoint, data=args.data, episodes=args.episodes,
                               samples=args.samples, windows=args.windows, batch=args.batch_size,
                               dynamics=args.dynamics, seed=args.seed, latent_cache=args.latent_cache, out=args.out,
                               progress=not args.no_progress, **f1)
        m = evaluate_component(job)
    except (ValueError, FileNotFoundError) as e:
        raise usage_error("eval", e) from e
    (_print_evaluator if args.model == "evaluator" else _print_copilot)(m, args)
    if args.out is not None:
        print(f"wrote {args.out / f'eval_{args.model}.json'} and {args.out / f'{args.model}_samples.png'}")
    return 0
