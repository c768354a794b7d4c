"""Identify the kinematic bicycle surrogate F_hat from recorded rollouts (Sec. II-F).

Fits on the training episodes of one or more Zarr demonstration stores and
reports the surrogate's position and heading error after 1.5 s and 3 s on
held-out episodes, next to the unfitted defaults.
"""

from __future__ import annotations

import argparse
from pathlib import Path


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--data", type=Path, nargs="+", required=True, help="Zarr demonstration store(s)")
    parser.add_argument("--out", type=Path, required=True, help="output JSON file of the fitted parameters")
    parser.add_argument("--iterations", type=int, default=400, help="Adam steps")
    parser.add_argument("--horizon", type=int, default=15, help="rollout length of the fitting loss (steps)")
    parser.add_argument("--val-fraction", type=float, default=0.2, help="fraction of episodes held out")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--no-progress", action="store_true", help="no progress bar")


def load_rollouts(paths: list[Path]):
    """States, actions and episode ends of the stores, concatenated."""
    import numpy as np

    from dsafe_agents.data.store import open_store

    states, actions, ends, offset = [], [], [], 0
    for path in paths:
        root = open_store(path)
        s = np.asarray(root["data/state"][:], dtype=np.float64)
        a = np.asarray(root["data/action"][:], dtype=np.float64)
        e = np.asarray(root["meta/episode_ends"][:], dtype=np.int64)
        states.append(s)
        actions.append(a)
        ends.append(e + offset)
        offset += len(s)
    return np.concatenate(states), np.concatenate(actions), np.concatenate(ends)


def split_rollouts(states, actions, ends, val_fraction: float, seed: int):
    """Train / held-out arrays, split by whole episodes."""
    import numpy as np

    from dsafe_agents.data.windows import split_episodes

    train_ids, val_ids = split_episodes(len(ends), val_fraction, seed)
    begins = np.concatenate([[0], ends[:-1]])

    def take(ids):
        idx = [np.arange(begins[i], ends[i]) for i in sorted(ids)]
        lengths = np.cumsum([len(i) for i in idx])
        flat = np.concatenate(idx)
        return states[flat], actions[flat], lengths

    return take(train_ids), take(val_ids)


def run(args: argparse.Namespace) -> int:
    import time

    import numpy as np
    import torch

    from dsafe_agents.surrogate import BicycleModel, FitConfig, fit_bicycle, pose_errors, window_starts

    if not 0 < args.val_fraction < 1:
        raise SystemExit(f"--val-fraction must be in (0, 1), got {args.val_fraction}")
    torch.manual_seed(args.seed)
    cfg = FitConfig(horizon=args.horizon, iterations=args.iterations, seed=args.seed)
    states, actions, ends = load_rollouts(args.data)
    (s_tr, a_tr, e_tr), (s_va, a_va, e_va) = split_rollouts(states, actions, ends, args.val_fraction, args.seed)
    print(f"config: {cfg}")
    print(f"data: {len(states)} steps in {len(ends)} episodes ({len(e_tr)} train, {len(e_va)} held out)")
    t0 = time.perf_counter()
    model = fit_bicycle(s_tr, a_tr, e_tr, cfg, progress=not args.no_progress)
    wall = time.perf_counter() - t0
    report = {"steps": int(len(states)), "episodes": int(len(ends)), "fit_seconds": round(wall, 2)}
    for name, m in (("default", BicycleModel()), ("fitted", model)):
        for horizon, label in ((15, "1.5s"), (30, "3.0s")):
            pos, head = pose_errors(m, s_va, a_va, window_starts(e_va, horizon), horizon)
            report[f"{name}_pos_err_{label}_mean"] = round(float(pos[:, -1].mean()), 3)
            report[f"{name}_pos_err_{label}_median"] = round(float(np.median(pos[:, -1])), 3)
            report[f"{name}_heading_err_{label}_mean"] = round(float(head[:, -1].mean()), 4)
    model.save(args.out, report=report)
    print(f"fitted parameters: {model.to_params()}")
    print(f"held-out error  (position in world units, heading in rad), fit took {wall:.1f} s:")
    for name in ("default", "fitted"):
        print(
            f"  {name:8s} after 1.5 s: pos {report[f'{name}_pos_err_1.5s_mean']:.2f} mean / "
            f"{report[f'{name}_pos_err_1.5s_median']:.2f} median, heading {report[f'{name}_heading_err_1.5s_mean']:.3f}"
            f" | after 3 s: pos {report[f'{name}_pos_err_3.0s_mean']:.2f} mean / "
            f"{report[f'{name}_pos_err_3.0s_median']:.2f} median, heading {report[f'{name}_heading_err_3.0s_mean']:.3f}"
        )
    print(f"wrote {args.out}")
    return 0
