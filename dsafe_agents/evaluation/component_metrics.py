"""Component metrics of Sec. IV-A for any evaluator or copilot backbone (diffusion, LSTM-GMM, BET).

One implementation, used by ``dsafe eval`` and ``dsafe ablate`` (Tables I, II, IV, V).

**Evaluator** (Tables I, IV): minADE-K / minAOE-K (K = 15) of :mod:`dsafe_agents.evaluator` on test
windows of the held-out episodes (:func:`test_windows`), sampled by :func:`sample_windows` and rolled out
to poses through the surrogate; the mean over windows, with the spread over tracks (each episode is one
track); the sampling time is one window's K samples. The recorded future actions rolled out through the
same surrogate give the floor of the metric (``recorded_actions_ADE`` / ``_AOE``). :func:`forecast_safety` asks
whether the forecasts are worth an alert: how often they leave the safe set where the recorded future does not.

**Copilot** (Tables II, V), the definition used here. On each of ``tracks`` episodes of a
*human* store (every episode is its own track: seed → track and obstacles), ``trials``
instants ``t`` are chosen (half, ``risky_fraction``, among the instants at which the human's own
recorded next ``t_pred`` steps leave the safe set ``V > 0`` or touch an obstacle: the moments a
copilot is called in; the rest evenly spaced; all with a full recorded future). At each instant
the copilot draws one plan from the recorded observation window. Then

* *predicted unsafe*: the plan's surrogate rollout (``F_hat`` from the recorded state) reaches
  ``V <= 0`` on the map's certificate (Eq. 3: ``R(s_t, A) <= 0``);
* *truly unsafe* (the positive class): executing the plan open-loop in the simulator from that
  instant (reset with the episode's seed, replay of the recorded actions ``a_0 .. a_{t-1}``,
  then the plan's ``t_pred`` actions) leaves the road (``info["off_road"]``) or hits an obstacle
  (``info["collision"]``) at some step.

F1 (and precision, recall) of *predicted* against *true* pools all ``tracks × trials`` plans; a
track with no true and no predicted positive has no F1 of its own, so the spread is given for
the rates only. Collision and off-road rates (Eq. 14) are the fractions of executed plans that
collided / went off-road, per track, mean ± std over tracks; the computation time is the
wall time of drawing one plan (with guidance where it is on), mean ± std over trials.
"""

from __future__ import annotations

import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import numpy as np
import torch

DEFAULT_LATENT_CACHE = Path("runs/latent_cache")
ALERT_HORIZON = 15  # steps (1.5 s) of a forecast an alert reads; the recorded actions' F_hat rollouts stay on the road
ALARM_FRACTION = 0.5  # a window is alarmed when more than this fraction of its K forecasts leave the safe set


def mean_std(values: Any) -> tuple[float, float]:
    """``(mean, std)`` of finite values (population std); ``(nan, nan)`` when there are none."""
    v = np.asarray(values, dtype=np.float64).ravel()
    v = v[np.isfinite(v)]
    return (float(v.mean()), float(v.std())) if len(v) else (float("nan"), float("nan"))


def store_env(root: Any) -> Any:
    """The env a demonstration store was recorded in (its ``env_id`` and ``env_kwargs`` attributes)."""
    import gymnasium as gym

    import dsafe_env  # noqa: F401  (registers the envs)

    return gym.make(root.attrs.get("env_id", "DSafeCarRacing-v0"), **dict(root.attrs.get("env_kwargs", {}) or {}))


def episode_maps(root: Any, episodes: Any) -> Iterator[tuple[int, Any]]:
    """``(e, env.unwrapped)`` for each episode index of ``episodes`` in turn, the env reset on its seed: the
    episode's own track, obstacles and certificate."""
    seeds = np.asarray(root["meta/episode_seeds"][:])
    env = store_env(root)
    try:
        for e in episodes:
            env.reset(seed=int(seeds[e]))
            yield int(e), env.unwrapped
    finally:
        env.close()


def f1_scores(predicted: Any, truth: Any) -> dict[str, float]:
    """Precision, recall and F1 of boolean predictions against boolean truth (positive = unsafe).

    Undefined ratios (no predicted positive for precision, no true positive for recall, neither
    for F1) are NaN, never silently 0 or 1.
    """
    p, t = np.asarray(predicted, dtype=bool).ravel(), np.asarray(truth, dtype=bool).ravel()
    if p.shape != t.shape:
        raise ValueError(f"predicted and truth must have the same length, got {p.shape} and {t.shape}")
    tp, fp, fn = int((p & t).sum()), int((p & ~t).sum()), int((~p & t).sum())
    tn = int(len(p) - tp - fp - fn)
    prec = tp / (tp + fp) if tp + fp else float("nan")
    rec = tp / (tp + fn) if tp + fn else float("nan")
    f1 = 2 * tp / (2 * tp + fp + fn) if 2 * tp + fp + fn else float("nan")
    return {"precision": prec, "recall": rec, "f1": f1, "tp": tp, "fp": fp, "fn": fn, "tn": tn}


# --------------------------------------------------------------------------- test windows
def test_episodes(spec: str, policy: Any, data: Path, n_episodes: int) -> list[int]:
    """The episodes a metric is computed on: ``"val"`` (the policy's held-out episodes of this store), ``"all"``
    or comma-separated indices.

    Raises:
        ValueError: a bad spec or an index outside the store.
    """
    if spec == "all":
        return list(range(n_episodes))
    if spec == "val":
        info = policy.train_info
        same = info.get("data") and Path(info["data"]).resolve() == Path(data).resolve()
        if same and info.get("val_episodes"):
            return [int(e) for e in info["val_episodes"]]
        print("the checkpoint was not trained on this store (or has no held-out episodes): using all episodes")
        return list(range(n_episodes))
    try:
        eps = [int(s) for s in spec.split(",") if s.strip()]
    except ValueError as e:
        raise ValueError(f"episodes must be 'val', 'all' or comma-separated indices, got {spec!r}") from e
    bad = [e for e in eps if not 0 <= e < n_episodes]
    if bad or not eps:
        raise ValueError(f"episodes {spec!r}: indices must be in 0..{n_episodes - 1}")
    return eps


class _Subset:
    def __init__(self, ds: Any, idx: np.ndarray) -> None:
        self.ds, self.idx = ds, idx

    def __len__(self) -> int:
        return len(self.idx)

    def __getitem__(self, i: int):
        return self.ds[int(self.idx[i])]


def test_windows(policy: Any, data: Path, root: Any, *, episodes: str = "val", windows: int = 200,
                 latent_cache: Path = DEFAULT_LATENT_CACHE, progress: bool = False) -> tuple[Any, list[int]]:
    """Up to ``windows`` test windows, evenly spaced over the episodes, whose recorded future lies inside them."""
    from dsafe_agents.data.store import episode_ranges
    from dsafe_agents.data.windows import WindowDataset
    from dsafe_agents.training import WindowTensors
    from dsafe_agents.training.data import store_latents

    cfg = policy.config
    ranges = episode_ranges(root)
    eps = test_episodes(episodes, policy, data, len(ranges))
    latents = None
    if cfg.use_vision:
        if policy.encoder is None:
            raise ValueError(f"{type(policy).__name__} conditions on vision but embeds no encoder")
        latents = store_latents(policy.encoder, root, data, latent_cache, progress)
    ds = WindowDataset(root, cfg.t_obs, cfg.t_pred, eps, latents)
    # WindowDataset holds one window per step of each selected episode, in order (its docstring)
    lengths = np.concatenate([np.full(int(ranges[e, 1] - ranges[e, 0]), int(ranges[e, 1] - ranges[e, 0]))
                              for e in eps])
    steps = np.concatenate([np.arange(int(ranges[e, 1] - ranges[e, 0])) for e in eps])
    if len(steps) != len(ds):
        raise RuntimeError(f"window dataset of {len(ds)} windows for {len(steps)} episode steps")
    ok = np.nonzero(steps + cfg.t_pred <= lengths - 1)[0]
    if len(ok) == 0:
        raise ValueError("no test window with a full recorded future in the selected episodes")
    pick = ok[np.unique(np.linspace(0, len(ok) - 1, min(windows, len(ok))).round().astype(int))]
    return WindowTensors.from_items(_Subset(ds, pick)), eps


def sample_windows(policy: Any, wins: Any, *, samples: int, batch: int = 16, seed: int = 0, progress: bool = False,
                   timing_repeats: int = 5) -> tuple[torch.Tensor, list[float]]:
    """Plans ``(N, K, t_pred, 2)`` for all windows, and the wall times of one window's K samples."""
    from tqdm import tqdm

    g = torch.Generator().manual_seed(seed)
    out = []
    for i in tqdm(range(0, len(wins), batch), desc="sampling", disable=not progress):
        out.append(policy.sample(wins.batch(slice(i, i + batch)), n=samples, generator=g))
    single = {k: v[0] for k, v in wins.batch(slice(0, 1)).items()}
    times = []
    for _ in range(timing_repeats):
        t0 = time.perf_counter()
        policy.sample(single, n=samples, generator=g)
        times.append(time.perf_counter() - t0)
    return torch.cat(out), times


# --------------------------------------------------------------------------- evaluator
def evaluator_metrics(
    policy: Any, data: Path, root: Any, *, windows: int = 200, samples: int = 15, episodes: str = "val",
    batch: int = 16, seed: int = 0, latent_cache: Path = DEFAULT_LATENT_CACHE, dynamics: Any = None,
    progress: bool = False, rollouts: bool = False,
) -> dict[str, Any]:
    """minADE-K / minAOE-K of Sec. IV-A on the test windows, with references and the sampling time.

    ``rollouts``: also return the sampled plans' and the recorded future's positions and the windows' states
    (``"positions"``, numpy arrays, for a figure).

    ``minADE_K`` / ``minAOE_K`` are means over the test windows; ``*_std`` is the spread over tracks (each
    episode is one track) of the per-track means. References: the recorded future actions through the same
    surrogate (the surrogate's own error, which no model can beat), holding the last human action, and the
    plans against the recorded actions' own rollout (the evaluator's error alone).
    """
    from dsafe_agents.evaluator import min_ade_k, min_aoe_k
    from dsafe_agents.surrogate import BicycleModel

    wins, eps = test_windows(policy, data, root, episodes=episodes, windows=windows, latent_cache=latent_cache,
                             progress=progress)
    plans, times = sample_windows(policy, wins, samples=samples, batch=batch, seed=seed, progress=progress)
    dyn = dynamics or BicycleModel.default()
    st = wins.tensors["state"][:, -1].double()
    prev = wins.tensors["past_action"][:, -1].double()
    fut = wins.tensors["future_state"].double()
    t_pred = int(policy.config.t_pred)
    with torch.no_grad():
        poses = dyn.rollout(st[:, None], plans.double(), prev[:, None])  # (N, K, T, 3)
        rec = dyn.rollout(st, wins.tensors["future_action"].double(), prev)  # recorded actions: surrogate floor
        hold = dyn.rollout(st, prev[:, None].expand(-1, t_pred, 2), prev)  # hold the last human action
    ade = min_ade_k(poses[..., :2], fut[..., :2]).numpy()
    aoe = min_aoe_k(poses[..., 2], fut[..., 2]).numpy()
    ep = wins.episode.numpy()
    tracks = sorted(set(ep.tolist()))
    per_ade = [float(ade[ep == e].mean()) for e in tracks]
    per_aoe = [float(aoe[ep == e].mean()) for e in tracks]

    def mean_min(pred: torch.Tensor, ref: torch.Tensor, fn) -> float:
        return float(fn(pred, ref).mean())

    out = {
        "windows": len(wins), "tracks": len(tracks), "episodes": eps, "K": samples,
        "t_obs": int(policy.config.t_obs), "t_pred": t_pred,
        "minADE_K": float(ade.mean()), "minADE_K_std": mean_std(per_ade)[1],
        "minAOE_K": float(aoe.mean()), "minAOE_K_std": mean_std(per_aoe)[1],
        "minADE_K_per_track": per_ade, "minAOE_K_per_track": per_aoe,
        "recorded_actions_ADE": mean_min(rec[:, None, :, :2], fut[..., :2], min_ade_k),
        "recorded_actions_AOE": mean_min(rec[:, None, :, 2], fut[..., 2], min_aoe_k),
        "hold_last_action_ADE": mean_min(hold[:, None, :, :2], fut[..., :2], min_ade_k),
        "hold_last_action_AOE": mean_min(hold[:, None, :, 2], fut[..., 2], min_aoe_k),
        "minADE_K_vs_recorded_rollout": mean_min(poses[..., :2], rec[..., :2], min_ade_k),
        "minAOE_K_vs_recorded_rollout": mean_min(poses[..., 2], rec[..., 2], min_aoe_k),
        "sample_time_s": float(np.median(times)), "sample_time_s_std": float(np.std(times)),
        "threads": torch.get_num_threads(),
    }
    refs = {"recorded_actions": rec[..., :2], "hold_last_action": hold[..., :2]}
    out.update(forecast_safety(root, ep, poses[..., :2], fut[..., :2], refs))
    if rollouts:
        out["positions"] = {"plans_xy": poses[..., :2].numpy(), "future_xy": fut[..., :2].numpy(), "state": st.numpy()}
    return out


def leaves_safe_set(certificate: Any, positions: torch.Tensor, horizon: int) -> np.ndarray:
    """Whether each rollout ``(..., T, 2)`` reaches ``V <= 0`` within its first ``horizon`` positions ``(...,)``."""
    v = certificate.value_torch(torch.as_tensor(positions[..., :horizon, :], dtype=torch.float32))
    return (v <= 0).any(dim=-1).numpy()


def forecast_safety(root: Any, episodes: np.ndarray, plans_xy: torch.Tensor, future_xy: torch.Tensor,
                    references: dict[str, torch.Tensor], *, horizon: int = ALERT_HORIZON) -> dict[str, Any]:
    """Is the forecast worth an alert? Its exits from the safe set against the recorded future's, per test window.

    A window is *safe* when the recorded future stays in ``V > 0`` for ``horizon`` steps, else *unsafe*; it is
    *alarmed* when more than :data:`ALARM_FRACTION` of its forecasts ``plans_xy`` ``(N, K, T, 2)`` (surrogate
    rollouts) leave the safe set within ``horizon`` steps. An alert read from the forecast raises false alarms on
    the safe windows and catches the unsafe ones. ``references`` are single rollouts ``(N, T, 2)`` (the recorded
    actions', the last command held), scored the same way. Each window's map is rebuilt from its episode's seed.
    """
    n = len(episodes)
    exits, truth = np.zeros(plans_xy.shape[:2], dtype=bool), np.zeros(n, dtype=bool)
    ref_exits = {name: np.zeros(n, dtype=bool) for name in references}
    for e, u in episode_maps(root, np.unique(episodes)):
        rows = np.nonzero(episodes == e)[0]
        exits[rows] = leaves_safe_set(u.certificate, plans_xy[rows], horizon)
        truth[rows] = leaves_safe_set(u.certificate, future_xy[rows], horizon)
        for name, xy in references.items():
            ref_exits[name][rows] = leaves_safe_set(u.certificate, xy[rows], horizon)
    alarmed = exits.mean(axis=1) > ALARM_FRACTION

    def rate(flags: np.ndarray, where: np.ndarray) -> float:
        return float(flags[where].mean()) if where.any() else float("nan")

    out = {"alert_horizon": horizon, "safe_windows": int((~truth).sum()), "unsafe_windows": int(truth.sum()),
           "forecast_exits_safe": rate(exits.mean(axis=1), ~truth),
           "false_alarms": rate(alarmed, ~truth), "alarm_recall": rate(alarmed, truth)}
    for name, flags in ref_exits.items():
        out[f"{name}_false_alarms"], out[f"{name}_alarm_recall"] = rate(flags, ~truth), rate(flags, truth)
    if "meta/episode_driver" in root:  # the store's drivers differ most: a breakdown by driver
        names = [d["name"] for d in root.attrs.get("drivers", [])]
        driver = np.asarray(root["meta/episode_driver"][:])[episodes]
        out["by_driver"] = {names[d]: {"safe_windows": int((~truth[driver == d]).sum()),
                                       "false_alarms": rate(alarmed, ~truth & (driver == d)),
                                       "alarm_recall": rate(alarmed, truth & (driver == d))}
                            for d in sorted(set(driver.tolist()))}
    return out


# --------------------------------------------------------------------------- copilot
def copilot_metrics(
    policy: Any, data: Path, root: Any, *, windows: int = 200, samples: int = 10, episodes: str = "val",
    batch: int = 16, seed: int = 0, latent_cache: Path = DEFAULT_LATENT_CACHE, dynamics: Any = None,
    progress: bool = False, rollouts: bool = False,
) -> dict[str, Any]:
    """Collision and off-road rates (Eq. 14) of sampled copilot plans rolled out through the surrogate.

    Each test window's plans are rolled out from its recorded state and checked on the episode's own track
    (rebuilt from its seed); the recorded expert actions give the reference. ``rollouts`` as in
    :func:`evaluator_metrics`.
    """
    from dsafe_agents.copilot import plan_safety
    from dsafe_agents.surrogate import BicycleModel

    wins, eps = test_windows(policy, data, root, episodes=episodes, windows=windows, latent_cache=latent_cache,
                             progress=progress)
    plans, times = sample_windows(policy, wins, samples=samples, batch=batch, seed=seed, progress=progress)
    dyn = dynamics or BicycleModel.default()
    st = wins.tensors["state"][:, -1].double()
    prev = wins.tensors["past_action"][:, -1].double()
    with torch.no_grad():
        xy = dyn.rollout(st[:, None], plans.double(), prev[:, None])[..., :2].numpy()  # (N, K, T, 2)
        rec = dyn.rollout(st, wins.tensors["future_action"].double(), prev)[..., :2].numpy()
    out: dict[str, list] = {"collision": [], "off_road": [], "rec_collision": [], "rec_off_road": []}
    ep_of = wins.episode.numpy()
    for e, u in episode_maps(root, np.unique(ep_of)):
        margin = float(u.config.get("collision_margin", 1.2)) if hasattr(u, "config") else 1.2
        sel = ep_of == e
        n, k, t, _ = xy[sel].shape
        for prefix, pts in (("", xy[sel].reshape(n * k, t, 2)), ("rec_", rec[sel])):
            safety = plan_safety(pts, u.road_mask, u.certificate, u.obstacles, margin)
            out[prefix + "collision"].append(safety["collision"])
            out[prefix + "off_road"].append(safety["off_road"])
    coll, off, rcoll, roff = (np.concatenate(out[k]) for k in ("collision", "off_road", "rec_collision",
                                                                "rec_off_road"))
    m = {
        "episodes": eps, "windows": len(wins), "samples_per_window": samples, "rollouts": int(len(coll)),
        "collision_rate": float(coll.mean()), "off_road_rate": float(off.mean()),
        "unsafe_rate": float((coll | off).mean()),
        "recorded_collision_rate": float(rcoll.mean()), "recorded_off_road_rate": float(roff.mean()),
        "sample_time_s": float(np.median(times)), "threads": torch.get_num_threads(),
    }
    if rollouts:
        m["positions"] = {"plans_xy": xy, "future_xy": wins.tensors["future_state"][..., :2].double().numpy(),
                         "state": st.numpy()}
    return m


def trial_instants(unsafe_ahead: np.ndarray, lo: int, hi: int, trials: int, risky_fraction: float) -> np.ndarray:
    """``trials`` instants in ``[lo, hi]``: up to ``risky_fraction`` of them where ``unsafe_ahead`` holds.

    Both groups are spread evenly over their candidates; fewer are returned when the range is short.
    """
    if not 0 <= risky_fraction <= 1:
        raise ValueError(f"risky_fraction must be in [0, 1], got {risky_fraction!r}")
    cand = np.arange(lo, hi + 1)
    if len(cand) == 0 or trials < 1:
        return np.zeros(0, dtype=int)
    risky = cand[unsafe_ahead[cand]]
    n_r = min(len(risky), int(round(trials * risky_fraction)))

    def spread(c, k):
        return c[np.unique(np.linspace(0, len(c) - 1, k).round().astype(int))] if k > 0 and len(c) else c[:0]

    pick = spread(risky, n_r)
    rest = np.setdiff1d(cand, pick)
    pick = np.union1d(pick, spread(rest, min(len(rest), trials - len(pick))))
    return pick.astype(int)


def _unsafe_ahead(sdf: np.ndarray, coll: np.ndarray, t_pred: int) -> np.ndarray:
    """Per step t: does the recorded future ``t+1 .. t+t_pred`` reach ``V <= 0`` or touch an obstacle?"""
    bad = (sdf <= 0) | coll
    c = np.concatenate([[0], np.cumsum(bad)])
    n = len(bad)
    t = np.arange(n)
    return (c[np.minimum(t + 1 + t_pred, n)] - c[np.minimum(t + 1, n)]) > 0


def _execute(env: Any, seed: int, past: np.ndarray, plan: np.ndarray) -> tuple[bool, bool, float]:
    """Replay ``past`` actions from ``reset(seed)``, then the plan; ``(off_road, collision, replay state error)``."""
    obs, _ = env.reset(seed=int(seed))
    for a in past:
        obs = env.step(a)[0]
    st = np.asarray(obs["state"], dtype=np.float64)
    off = coll = False
    for a in plan:
        _, _, term, trunc, info = env.step(np.clip(a, -1, 1))
        off |= bool(info["off_road"])
        coll |= bool(info["collision"])
        if term or trunc:
            break
    return off, coll, st


def copilot_trials(
    policy: Any, data: Path, root: Any, *, tracks: int = 20, trials: int = 10, risky_fraction: float = 0.5,
    guided: bool = False, guidance: Any = None, seed: int = 0, latent_cache: Path = DEFAULT_LATENT_CACHE,
    dynamics: Any = None, progress: bool = False,
) -> dict[str, Any]:
    """The copilot's F1 of unsafe-plan detection, collision and off-road rates, plan time (module docstring).

    ``guided=True`` (diffusion copilots only) draws the copilot's plan as the controller does
    (:func:`~dsafe_agents.controller.selection.certified_plan`) at ρ = 1 with ``guidance`` (a ``GuidanceConfig``)
    and one candidate, the paper's single safety-guided sample (Eq. 6); otherwise ``policy.sample``.
    """
    from tqdm import tqdm

    from dsafe_agents.data.store import episode_ranges
    from dsafe_agents.data.windows import WindowDataset
    from dsafe_agents.risk import horizon_certificate
    from dsafe_agents.surrogate import BicycleModel
    from dsafe_agents.training.data import store_latents

    if guided and not hasattr(policy, "denoise"):
        raise ValueError(f"{type(policy).__name__} has no diffusion chain: safety guidance needs a diffusion copilot")
    cfg = policy.config
    dyn = dynamics or BicycleModel.default()
    ranges = episode_ranges(root)
    if tracks < 1 or trials < 1:
        raise ValueError(f"tracks and trials must be >= 1, got {tracks}, {trials}")
    eps = list(range(min(tracks, len(ranges))))
    latents = None
    if cfg.use_vision:
        if policy.encoder is None:
            raise ValueError("the copilot conditions on vision but embeds no encoder")
        latents = store_latents(policy.encoder, root, data, latent_cache, progress)
    ds = WindowDataset(root, cfg.t_obs, cfg.t_pred, eps, latents)
    seeds = np.asarray(root["meta/episode_seeds"][:])
    sdf_all = np.asarray(root["data/sdf"][: int(ranges[-1, 1])], dtype=np.float64)
    coll_all = np.asarray(root["data/collision"][: int(ranges[-1, 1])], dtype=bool)
    act_all = np.asarray(root["data/action"][: int(ranges[-1, 1])], dtype=np.float64)
    env = store_env(root)
    g = torch.Generator().manual_seed(seed)
    rec: dict[str, list] = {k: [] for k in ("track", "t", "predicted", "off_road", "collision", "time", "min_v",
                                            "replay_err", "risky")}
    with tqdm(total=len(eps) * trials, desc=f"copilot trials {getattr(policy, 'KIND', '')}", disable=not progress,
              mininterval=1.0) as bar:
        for e in eps:
            a, b = int(ranges[e, 0]), int(ranges[e, 1])
            ahead = _unsafe_ahead(sdf_all[a:b], coll_all[a:b], cfg.t_pred)
            ts = trial_instants(ahead, cfg.t_obs, b - a - 1 - cfg.t_pred, trials, risky_fraction)
            base = int(sum(ranges[j, 1] - ranges[j, 0] for j in eps if j < e))  # first window of episode e
            env.reset(seed=int(seeds[e]))
            u = env.unwrapped
            for t in ts:
                item = ds[base + int(t)]
                win = {k: v for k, v in item.items() if k in ("state", "latent")}
                state, prev = item["state"][-1], item["past_action"][-1]
                t0 = time.perf_counter()
                plan = _trial_plan(policy, win, state, prev, u.certificate, dyn, g, guided=guided, guidance=guidance)
                rec["time"].append(time.perf_counter() - t0)
                with torch.no_grad():
                    v = float(horizon_certificate(u.certificate, dyn, state, plan, prev))
                off, coll, st = _execute(env, int(seeds[e]), act_all[a : a + int(t)], plan.numpy())
                err = float(np.abs(st[:2] - item["state"][-1, :2].numpy()).max())
                for k, val in (("track", e), ("t", int(t)), ("predicted", v <= 0), ("off_road", off),
                               ("collision", coll), ("min_v", v), ("replay_err", err), ("risky", bool(ahead[t]))):
                    rec[k].append(val)
                bar.update(1)
    env.close()
    return _trial_summary(rec, eps, guided)


def _trial_plan(policy: Any, win: dict, state: Any, prev: Any, certificate: Any, dyn: Any,
                generator: torch.Generator, *, guided: bool, guidance: Any) -> torch.Tensor:
    """One plan of a trial: the copilot's plan (:func:`~dsafe_agents.controller.selection.certified_plan`) at ρ = 1
    with ``guidance``, one candidate and no margin, when ``guided``; else ``policy.sample``."""
    if guided:
        from dsafe_agents.controller.selection import PlanRequest, SelectionConfig, certified_plan
        from dsafe_agents.risk import MarginConfig, ReplanContext

        single = SelectionConfig(candidates=1, escalate=False, recovery=False)  # the paper's one guided sample
        request = PlanRequest(policy, win, ReplanContext(state, certificate, dyn, prev), 1.0, None, guidance, None,
                              single, MarginConfig.paper(), generator=generator)
        return certified_plan(request).plan
    return policy.sample(win, n=1, generator=generator)[0]


def _trial_summary(rec: dict[str, list], eps: list[int], guided: bool) -> dict[str, Any]:
    """:func:`copilot_trials`'s figures from its per-trial records."""
    pred, off, coll = (np.asarray(rec[k], dtype=bool) for k in ("predicted", "off_road", "collision"))
    track = np.asarray(rec["track"])
    f1 = f1_scores(pred, off | coll)
    per_coll = [float(coll[track == e].mean()) for e in eps if (track == e).any()]
    per_off = [float(off[track == e].mean()) for e in eps if (track == e).any()]
    (mc, sc), (mo, so), (mt, stt) = mean_std(per_coll), mean_std(per_off), mean_std(rec["time"])
    return {
        "tracks": len(per_coll), "trials": int(len(pred)), "guided": bool(guided), **f1,
        "collision_rate": mc, "collision_rate_std": sc, "off_road_rate": mo, "off_road_rate_std": so,
        "unsafe_rate": float((off | coll).mean()), "predicted_unsafe_rate": float(pred.mean()),
        "risky_trials": int(np.sum(rec["risky"])),
        "sample_time_s": mt, "sample_time_s_std": stt,
        "replay_error_max": float(np.max(rec["replay_err"])) if rec["replay_err"] else float("nan"),
        "per_trial": rec,
    }
