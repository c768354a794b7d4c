"""Where a handover's jerk comes from: Eq. 15's action steps, step by step over the handover window.

Runs triggered handovers (the wrapper's defaults, shipped models) for each method on track seeds
``--seed ..`` of each human and prints, per method: handovers, success, mean jerk and fidelity (Eq. 15,
16; also over the paper's window as written, ``paper_window_table``), and the mean
``||a_{t+1} - a_t||`` at each step of the window (the lead-in step from the last human action first)
for the executed actions and for the human's own commands at the same steps. Then the mean
absolute step of steering and of the longitudinal command separately. ``--set name=value`` overrides a
``SharedAutonomyConfig`` field by its dotted name (``dsafe config --fields`` lists them; JSON values), e.g.
``--set guidance.smoothness=0`` for the guidance without its smoothness term.
Defaults: the development seeds 60000+, not the benchmark's.

Usage: ``python benchmarks/handover_jerk_steps.py --methods diffusion_safe,hard_switch --episodes 20
[--set guidance.smoothness=0.1]``
"""

from __future__ import annotations

import argparse
import json
import os
from dataclasses import asdict

os.environ.setdefault("SDL_VIDEODRIVER", "dummy")

import numpy as np  # noqa: E402

from dsafe_agents.configuration import parse_assignments  # noqa: E402
from dsafe_agents.controller import SharedAutonomyConfig  # noqa: E402
from dsafe_agents.evaluation.benchmark import BenchmarkConfig, assisted_episode  # noqa: E402
from dsafe_agents.evaluation.workers import model_pool, worker_models  # noqa: E402
from dsafe_agents.policies import load_default_models  # noqa: E402


def _episode(job: tuple) -> dict | None:
    method, human, seed, cfg = job
    res = assisted_episode(method, human, seed, worker_models(), cfg)
    tr, rec = res["trace"], res["record"]
    if not rec["triggered"]:
        return None
    s, e = rec["trigger_step"], rec["window_end"]  # the handover window the record's metrics were taken over
    lo = max(0, s - 1)  # the lead-in step, as the jerk metric counts it
    return {"method": method, "executed": np.array(tr["executed"][lo: e + 1]),
            "human": np.array(tr["human"][lo: e + 1]), "success": rec["success"], "jerk": rec["jerk"],
            "fidelity": rec["fidelity"], "paper_jerk": rec["paper_window_jerk"],
            "paper_fidelity": rec["paper_window_fidelity"], "paper_steps": rec["paper_window_steps"]}


def _per_step(results: list[dict], key: str) -> np.ndarray:
    """Mean ``||a_{t+1} - a_t||`` at each step of the window, over the shortest window of ``results``."""
    n = min(len(r[key]) for r in results) - 1
    return np.mean([np.linalg.norm(np.diff(r[key], axis=0), axis=1)[:n] for r in results], axis=0)


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--methods", default="diffusion_safe,hard_switch", help="comma-separated handover methods")
    p.add_argument("--humans", default="distracted,aggressive,novice", help="comma-separated human presets")
    p.add_argument("--episodes", type=int, default=20, help="track seeds per human")
    p.add_argument("--seed", type=int, default=60000, help="first track seed (default: development seeds)")
    p.add_argument("--workers", type=int, default=2, help="worker processes")
    p.add_argument("--set", action="append", default=[], metavar="NAME=VALUE", dest="overrides",
                   help="override a SharedAutonomyConfig field by its dotted name, e.g. --set "
                        "selection.continuity=6 or --set guidance.smoothness=0 (repeatable)")
    a = p.parse_args()
    try:
        assist = SharedAutonomyConfig().override(parse_assignments(a.overrides))
        cfg = BenchmarkConfig(episodes=a.episodes, humans=tuple(a.humans.split(",")),
                              methods=tuple(a.methods.split(",")), seed=a.seed, workers=a.workers, assist=assist)
    except ValueError as e:
        p.error(str(e))
    print("config:", json.dumps({k: v for k, v in asdict(cfg).items() if k != "env_kwargs"}))
    jobs = [(m, h, cfg.seed + i, cfg) for h in cfg.humans for i in range(cfg.episodes) for m in cfg.methods]
    with model_pool(load_default_models(), cfg.workers, ordered=True) as run:
        results = [r for r in run(_episode, jobs) if r is not None]
    for m in cfg.methods:
        rs = [r for r in results if r["method"] == m]
        if not rs:
            print(f"{m}: no handover triggered")
            continue
        step = {k: _per_step(rs, k) for k in ("executed", "human")}
        axis = {k: np.mean(np.concatenate([np.abs(np.diff(r[k], axis=0)) for r in rs]), axis=0)
                for k in ("executed", "human")}
        print(f"\n{m}: {len(rs)} handovers, success {np.mean([r['success'] for r in rs]):.3f}, "
              f"jerk {np.mean([r['jerk'] for r in rs]):.3f}, fidelity {np.mean([r['fidelity'] for r in rs]):.3f}")
        print(f"  paper's window as written: {np.mean([r['paper_steps'] for r in rs]):.1f} steps, "
              f"jerk {np.mean([r['paper_jerk'] for r in rs]):.3f}, "
              f"fidelity {np.mean([r['paper_fidelity'] for r in rs]):.3f}")
        print("  per step, executed:", " ".join(f"{v:.3f}" for v in step["executed"]))
        print("  per step, human:   ", " ".join(f"{v:.3f}" for v in step["human"]))
        print("  |step| steer, longitudinal: executed {:.3f} {:.3f}, human {:.3f} {:.3f}".format(
            *axis["executed"], *axis["human"]))


if __name__ == "__main__":
    main()
