"""Evaluate a trained evaluator (minADE-K / minAOE-K) or copilot (rollout collision / off-road rates) (Sec. IV-A).

``dsafe eval evaluator --checkpoint runs/evaluator/evaluator.pt --data data/eval.zarr``
samples K = 15 intent plans per test window of the held-out episodes, rolls
each out through the kinematic surrogate from the window's current state and
reports minADE-K (world units) and minAOE-K (rad) against the recorded future
poses, with the sampling time. ``dsafe eval copilot --checkpoint
runs/copilot/copilot.pt --data data/copilot.zarr`` samples copilot plans on
the held-out episodes' windows, rolls them out on the episode's own track
(rebuilt from its seed) and reports the collision and off-road rates of Eq. 14.
Both print the same figures for the recorded future actions as a reference.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path


def add_arguments(parser: argparse.ArgumentParser) -> None:
    sub = parser.add_subparsers(dest="model", metavar="MODEL", required=True)
    for kind in ("evaluator", "copilot"):
        p = sub.add_parser(
            kind, help=f"metrics of a trained {kind}", formatter_class=argparse.ArgumentDefaultsHelpFormatter
        )
        p.add_argument("--checkpoint", type=Path, required=True, help=f"{kind}.pt from `dsafe train {kind}`")
        p.add_argument("--data", type=Path, required=True, help="demonstration store with the test episodes")
        p.add_argument("--episodes", default="val",
                       help="'val' (the checkpoint's held-out episodes of this store), 'all', or indices '0,3,7'")
        p.add_argument("--samples", type=int, default=15 if kind == "evaluator" else 10, help="samples per window (K)")
        p.add_argument("--windows", type=int, default=200, help="test windows (evenly spaced over the episodes)")
        p.add_argument("--batch", type=int, default=16, help="windows sampled together")
        p.add_argument("--dynamics", type=Path, default=None, help="bicycle-model JSON (default: the shipped one)")
        p.add_argument("--seed", type=int, default=0, help="sampling seed")
        p.add_argument("--threads", type=int, default=1, help="torch threads")
        p.add_argument("--latent-cache", type=Path, default=Path("runs/latent_cache"), help="latent cache folder")
        p.add_argument("--out", type=Path, default=None, help="write metrics.json here")
        if kind == "copilot":  # issue 7: F1 of unsafe-plan detection (dsafe_agents.baselines.metrics)
            p.add_argument("--f1-tracks", type=int, default=0,
                           help="also run the F1 trials on this many tracks (episodes) of --f1-data (0: skip)")
            p.add_argument("--f1-trials", type=int, default=10, help="trials per track")
            p.add_argument("--f1-data", type=Path, default=None, help="human store for the trials (default: --data)")
            p.add_argument("--guided", action="store_true", help="F1 trials with safety-guided plans (diffusion)")
        p.add_argument("--no-progress", action="store_true", help="no progress bar")


def _episodes(spec: str, policy, data: Path, n_ep: int) -> list[int]:
    if spec == "all":
        return list(range(n_ep))
    if spec == "val":
        info = policy.train_info
        same = info.get("data") and Path(info["data"]).resolve() == data.resolve()
        if same and info.get("val_episodes"):
            return [int(e) for e in info["val_episodes"]]
        print("the checkpoint was not trained on this store (or has no held-out episodes): using all episodes")
        return list(range(n_ep))
    try:
        eps = [int(s) for s in spec.split(",") if s.strip()]
    except ValueError as e:
        raise SystemExit(f"--episodes must be 'val', 'all' or comma-separated indices, got {spec!r}") from e
    bad = [e for e in eps if not 0 <= e < n_ep]
    if bad or not eps:
        raise SystemExit(f"--episodes {spec!r}: indices must be in 0..{n_ep - 1}")
    return eps


def _windows(policy, args, root):
    """Test windows whose recorded future lies inside the episode (no end padding)."""
    import numpy as np

    from dsafe_agents.data.store import episode_ranges
    from dsafe_agents.data.windows import WindowDataset
    from dsafe_agents.models import VisualAutoencoder  # noqa: F401
    from dsafe_agents.training import WindowTensors
    from dsafe_agents.training.data import store_latents

    cfg = policy.config
    ranges = episode_ranges(root)
    eps = _episodes(args.episodes, policy, args.data, len(ranges))
    latents = None
    if cfg.use_vision:
        if policy.encoder is None:
            raise SystemExit(f"{args.checkpoint}: conditions on vision but embeds no encoder")
        latents = store_latents(policy.encoder, root, args.data, args.latent_cache, not args.no_progress)
    ds = WindowDataset(root, cfg.t_obs, cfg.t_pred, eps, latents)
    # WindowDataset holds one window per step of each selected episode, in order (its docstring)
    lengths = np.concatenate([np.full(int(ranges[e, 1] - ranges[e, 0]), int(ranges[e, 1] - ranges[e, 0]))
                              for e in eps])
    steps = np.concatenate([np.arange(int(ranges[e, 1] - ranges[e, 0])) for e in eps])
    if len(steps) != len(ds):
        raise RuntimeError(f"window dataset of {len(ds)} windows for {len(steps)} episode steps")
    ok = np.nonzero(steps + cfg.t_pred <= lengths - 1)[0]
    if len(ok) == 0:
        raise SystemExit("no test window with a full recorded future in the selected episodes")
    pick = ok[np.unique(np.linspace(0, len(ok) - 1, min(args.windows, len(ok))).round().astype(int))]
    return WindowTensors.from_items(_Subset(ds, pick)), eps


class _Subset:
    def __init__(self, ds, idx) -> None:
        self.ds, self.idx = ds, idx

    def __len__(self) -> int:
        return len(self.idx)

    def __getitem__(self, i: int):
        return self.ds[int(self.idx[i])]


def _sample_all(policy, wins, args):
    """Plans ``(N, K, t_pred, 2)`` for all windows, and the time of one window's K samples."""
    import time

    import torch
    from tqdm import tqdm

    g = torch.Generator().manual_seed(args.seed)
    out = []
    for i in tqdm(range(0, len(wins), args.batch), desc="sampling", disable=args.no_progress):
        b = wins.batch(slice(i, i + args.batch))
        out.append(policy.sample(b, n=args.samples, generator=g))
    one = wins.batch(slice(0, 1))
    single = {k: v[0] for k, v in one.items()}
    times = []
    for _ in range(5):
        t0 = time.perf_counter()
        policy.sample(single, n=args.samples, generator=g)
        times.append(time.perf_counter() - t0)
    return torch.cat(out), times


def _sampler_label(policy) -> str:
    """How one sample is drawn: the diffusion chain's K steps, or a baseline's single forward pass."""
    schedule = getattr(policy, "schedule", None)
    return f"K={schedule.K} steps" if schedule is not None else "one forward pass"


def _dynamics(args):
    from dsafe_agents.dynamics import BicycleModel

    return BicycleModel.load(args.dynamics) if args.dynamics else BicycleModel.default()


def _report(args, metrics: dict) -> None:
    if args.out is not None:
        args.out.mkdir(parents=True, exist_ok=True)
        (args.out / f"eval_{args.model}.json").write_text(json.dumps(metrics, indent=2))
        print(f"wrote {args.out / f'eval_{args.model}.json'}")


def _plans_figure(xy, true_xy, state, path: Path, title: str, n: int = 4) -> None:
    """Rolled-out sampled plans (thin) and the recorded future (black) of ``n`` windows, in the car's frame."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    import numpy as np

    idx = np.linspace(0, len(xy) - 1, n).round().astype(int)
    fig, axes = plt.subplots(1, n, figsize=(3.2 * n, 3.4))
    for ax, i in zip(np.atleast_1d(axes), idx, strict=True):
        x0, y0, th = (float(v) for v in state[i, :3])
        c, s = np.cos(th), np.sin(th)

        def ego(p, x0=x0, y0=y0, c=c, s=s):  # forward = up, right = right
            d = p - np.array([x0, y0])
            return np.stack([d[..., 0] * s - d[..., 1] * c, d[..., 0] * c + d[..., 1] * s], -1)

        for k in range(xy.shape[1]):
            e = ego(xy[i, k])
            ax.plot(e[:, 0], e[:, 1], lw=0.8, alpha=0.6)
        e = ego(true_xy[i])
        ax.plot(e[:, 0], e[:, 1], "k-", lw=2, label="recorded")
        ax.plot([0], [0], "bs")
        ax.set_aspect("equal", adjustable="datalim")
        ax.set_title(f"window {i}", fontsize=8)
    np.atleast_1d(axes)[0].legend(fontsize=7, loc="lower left")
    fig.suptitle(title, fontsize=9)
    fig.tight_layout()
    fig.savefig(path, dpi=90)
    plt.close(fig)


def _eval_evaluator(policy, args, root) -> int:
    import numpy as np
    import torch

    from dsafe_agents.evaluator import min_ade_k, min_aoe_k

    wins, eps = _windows(policy, args, root)
    plans, times = _sample_all(policy, wins, args)
    dyn = _dynamics(args)
    st = wins.tensors["state"][:, -1].double()
    prev = wins.tensors["past_action"][:, -1].double()
    fut = wins.tensors["future_state"].double()
    with torch.no_grad():
        poses = dyn.rollout(st[:, None], plans.double(), prev[:, None])  # (N, K, T, 3)
        rec = dyn.rollout(st, wins.tensors["future_action"].double(), prev)  # recorded actions: surrogate floor
    ade = min_ade_k(poses[..., :2], fut[..., :2]).numpy()
    aoe = min_aoe_k(poses[..., 2], fut[..., 2]).numpy()
    with torch.no_grad():  # a trivial reference: hold the last human action for the whole horizon
        hold = dyn.rollout(st, prev[:, None].expand(-1, policy.config.t_pred, 2), prev)
    hold_ade = min_ade_k(hold[:, None, :, :2], fut[..., :2]).numpy()
    hold_aoe = min_aoe_k(hold[:, None, :, 2], fut[..., 2]).numpy()
    # the evaluator's own error: its plans against the recorded plan, both through the surrogate
    ade_sur = min_ade_k(poses[..., :2], rec[..., :2]).numpy()
    aoe_sur = min_aoe_k(poses[..., 2], rec[..., 2]).numpy()
    floor_ade = min_ade_k(rec[:, None, :, :2], fut[..., :2]).numpy()
    floor_aoe = min_aoe_k(rec[:, None, :, 2], fut[..., 2]).numpy()
    m = {
        "checkpoint": str(args.checkpoint), "data": str(args.data), "episodes": eps, "windows": len(wins),
        "K": args.samples, "t_obs": policy.config.t_obs, "t_pred": policy.config.t_pred,
        "minADE_K": float(ade.mean()), "minADE_K_std": float(ade.std()),
        "minAOE_K": float(aoe.mean()), "minAOE_K_std": float(aoe.std()),
        "recorded_actions_ADE": float(floor_ade.mean()), "recorded_actions_AOE": float(floor_aoe.mean()),
        "hold_last_action_ADE": float(hold_ade.mean()), "hold_last_action_AOE": float(hold_aoe.mean()),
        "minADE_K_vs_recorded_rollout": float(ade_sur.mean()), "minAOE_K_vs_recorded_rollout": float(aoe_sur.mean()),
        "sample_time_s": float(np.median(times)), "sample_time_s_std": float(np.std(times)),
        "threads": torch.get_num_threads(),
    }
    print(f"evaluator {args.checkpoint} on {len(wins)} windows of {len(eps)} episodes of {args.data}")
    print(f"minADE-{args.samples}: {m['minADE_K']:.3f} ± {m['minADE_K_std']:.3f} world units "
          f"(horizon {policy.config.t_pred} steps)")
    print(f"minAOE-{args.samples}: {m['minAOE_K']:.3f} ± {m['minAOE_K_std']:.3f} rad")
    if args.out is not None:
        args.out.mkdir(parents=True, exist_ok=True)
        _plans_figure(poses[..., :2].numpy(), fut[..., :2].numpy(), st.numpy(), args.out / "evaluator_samples.png",
                      f"evaluator: {args.samples} sampled intent plans (through the surrogate) vs the recorded future, "
                      f"car frame (world units)")
    print(f"reference, the recorded future actions through the same surrogate: ADE {m['recorded_actions_ADE']:.3f}, "
          f"AOE {m['recorded_actions_AOE']:.3f} rad")
    print(f"reference, holding the last human action: ADE {m['hold_last_action_ADE']:.3f}, "
          f"AOE {m['hold_last_action_AOE']:.3f} rad")
    print(f"against the recorded actions' own surrogate rollout (the evaluator's error alone): minADE-{args.samples} "
          f"{m['minADE_K_vs_recorded_rollout']:.3f}, minAOE-{args.samples} {m['minAOE_K_vs_recorded_rollout']:.3f} rad")
    print(f"sampling time for one window x {args.samples} samples ({_sampler_label(policy)}, "
          f"{m['threads']} thread(s)): "
          f"{m['sample_time_s'] * 1e3:.1f} ms")
    _report(args, m)
    return 0


def _eval_copilot(policy, args, root) -> int:
    import gymnasium as gym
    import numpy as np
    import torch

    import dsafe_env  # noqa: F401  (registers the envs)
    from dsafe_agents.copilot import plan_safety

    wins, eps = _windows(policy, args, root)
    plans, times = _sample_all(policy, wins, args)
    dyn = _dynamics(args)
    st = wins.tensors["state"][:, -1].double()
    prev = wins.tensors["past_action"][:, -1].double()
    with torch.no_grad():
        xy = dyn.rollout(st[:, None], plans.double(), prev[:, None])[..., :2].numpy()  # (N, K, T, 2)
        rec = dyn.rollout(st, wins.tensors["future_action"].double(), prev)[..., :2].numpy()
    seeds = np.asarray(root["meta/episode_seeds"][:])
    env_id = root.attrs.get("env_id", "DSafeCarRacing-v0")
    env_kwargs = dict(root.attrs.get("env_kwargs", {}) or {})
    coll, off, rcoll, roff = [], [], [], []
    env = gym.make(env_id, **env_kwargs)
    margin = float(env.unwrapped.config.get("collision_margin", 1.2)) if hasattr(env.unwrapped, "config") else 1.2
    ep_of = wins.episode.numpy()
    for e in np.unique(ep_of):
        env.reset(seed=int(seeds[e]))
        u = env.unwrapped
        sel = ep_of == e
        n, k, t, _ = xy[sel].shape
        s = plan_safety(xy[sel].reshape(n * k, t, 2), u.road_mask, u.certificate, u.obstacles, margin)
        coll.append(s["collision"])
        off.append(s["off_road"])
        r = plan_safety(rec[sel], u.road_mask, u.certificate, u.obstacles, margin)
        rcoll.append(r["collision"])
        roff.append(r["off_road"])
    env.close()
    coll, off, rcoll, roff = (np.concatenate(v) for v in (coll, off, rcoll, roff))
    m = {
        "checkpoint": str(args.checkpoint), "data": str(args.data), "episodes": eps, "windows": len(wins),
        "samples_per_window": args.samples, "rollouts": int(len(coll)),
        "collision_rate": float(coll.mean()), "off_road_rate": float(off.mean()),
        "unsafe_rate": float((coll | off).mean()),
        "recorded_collision_rate": float(rcoll.mean()), "recorded_off_road_rate": float(roff.mean()),
        "sample_time_s": float(np.median(times)), "threads": torch.get_num_threads(),
    }
    print(f"copilot {args.checkpoint} on {len(wins)} windows of {len(eps)} episodes of {args.data}, "
          f"{args.samples} plans each ({len(coll)} rollouts through the surrogate)")
    print(f"collision rate {m['collision_rate']:.3f}, off-road rate {m['off_road_rate']:.3f} (Eq. 14)")
    if args.out is not None:
        args.out.mkdir(parents=True, exist_ok=True)
        _plans_figure(xy, wins.tensors["future_state"][..., :2].double().numpy(), st.numpy(),
                      args.out / "copilot_samples.png",
                      f"copilot: {args.samples} sampled plans (through the surrogate) vs the recorded expert future, "
                      f"car frame (world units)")
    print(f"reference, the recorded expert actions through the same surrogate: collision "
          f"{m['recorded_collision_rate']:.3f}, off-road {m['recorded_off_road_rate']:.3f}")
    print(f"sampling time for one window x {args.samples} plans ({_sampler_label(policy)}, {m['threads']} thread(s)): "
          f"{m['sample_time_s'] * 1e3:.1f} ms")
    if args.f1_tracks > 0:
        from dsafe_agents.baselines.metrics import copilot_trials
        from dsafe_agents.data.store import open_store

        f1_data = args.f1_data or args.data
        try:
            t = copilot_trials(policy, f1_data, open_store(f1_data), tracks=args.f1_tracks, trials=args.f1_trials,
                               guided=args.guided, seed=args.seed, latent_cache=args.latent_cache,
                               dynamics=dyn, progress=not args.no_progress)
        except ValueError as e:
            raise SystemExit(str(e)) from e
        m["f1_trials"] = {k: v for k, v in t.items() if k != "per_trial"}
        print(f"F1 of unsafe-plan detection on {t['tracks']} tracks x {args.f1_trials} trials of {f1_data} "
              f"({'guided' if args.guided else 'unguided'} plans executed in the simulator): F1 {t['f1']:.3f} "
              f"(precision {t['precision']:.3f}, recall {t['recall']:.3f}); executed collision "
              f"{t['collision_rate']:.3f} ± {t['collision_rate_std']:.3f}, off-road "
              f"{t['off_road_rate']:.3f} ± {t['off_road_rate_std']:.3f} over tracks")
    _report(args, m)
    return 0


def run(args: argparse.Namespace) -> int:
    import torch

    from dsafe_agents.copilot import Copilot
    from dsafe_agents.data.store import open_store
    from dsafe_agents.evaluator import Evaluator

    if args.threads < 1 or args.samples < 1 or args.windows < 1 or args.batch < 1:
        raise SystemExit("--threads, --samples, --windows and --batch must be >= 1")
    torch.set_num_threads(args.threads)
    cls = Evaluator if args.model == "evaluator" else Copilot
    try:
        from dsafe_agents.baselines.base import is_baseline_checkpoint, load_baseline

        # an LSTM-GMM / BET checkpoint (issue 7) is a drop-in evaluator/copilot: same windows and sample()
        policy = load_baseline(args.checkpoint, args.model) if is_baseline_checkpoint(args.checkpoint) \
            else cls.load(args.checkpoint)
    except (ValueError, FileNotFoundError) as e:
        raise SystemExit(str(e)) from e
    root = open_store(args.data)
    return _eval_evaluator(policy, args, root) if args.model == "evaluator" else _eval_copilot(policy, args, root)
