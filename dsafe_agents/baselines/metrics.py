"""Component metrics of Sec. IV-A for any evaluator or copilot backbone (diffusion, LSTM-GMM, BET), per track.

**Evaluator** (Tables I, IV): minADE-K / minAOE-K (K = 15) of :mod:`dsafe_agents.evaluator`
on the held-out episodes' windows, computed by the ``dsafe eval evaluator`` code (its window
selection, sampling and surrogate rollout), then averaged per episode (each episode is one
track) and reported as mean ± std over tracks; the sampling time is one window's K samples.
The recorded future actions rolled out through the same surrogate give the floor of the metric
(``recorded_actions_ADE`` / ``_AOE``: the surrogate's own error, which no model can beat).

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
from argparse import Namespace
from pathlib import Path
from typing import Any

import numpy as np
import torch


def mean_std(values: Any) -> tuple[float, float]:
    """``(mean, std)`` of finite values (population std); ``(nan, nan)`` when there are none."""
    v = np.asarray(values, dtype=np.float64).ravel()
    v = v[np.isfinite(v)]
    return (float(v.mean()), float(v.std())) if len(v) else (float("nan"), float("nan"))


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


# --------------------------------------------------------------------------- evaluator
def evaluator_metrics(
    policy: Any, data: Path, root: Any, *, windows: int = 200, samples: int = 15, episodes: str = "val",
    batch: int = 16, seed: int = 0, latent_cache: Path = Path("runs/latent_cache"), dynamics: Any = None,
    progress: bool = False,
) -> dict[str, Any]:
    """minADE-K / minAOE-K per track (mean ± std over tracks) and sampling time, by the ``dsafe eval`` code."""
    from dsafe_agents.commands.eval import _sample_all, _windows
    from dsafe_agents.dynamics import BicycleModel
    from dsafe_agents.evaluator import min_ade_k, min_aoe_k

    args = Namespace(data=Path(data), episodes=episodes, windows=windows, samples=samples, batch=batch, seed=seed,
                     latent_cache=Path(latent_cache), no_progress=not progress, checkpoint="(in memory)")
    wins, eps = _windows(policy, args, root)
    plans, times = _sample_all(policy, wins, args)
    dyn = dynamics or BicycleModel.default()
    st = wins.tensors["state"][:, -1].double()
    prev = wins.tensors["past_action"][:, -1].double()
    fut = wins.tensors["future_state"].double()
    with torch.no_grad():
        poses = dyn.rollout(st[:, None], plans.double(), prev[:, None])
        rec = dyn.rollout(st, wins.tensors["future_action"].double(), prev)  # recorded actions: surrogate floor
    ade = min_ade_k(poses[..., :2], fut[..., :2]).numpy()
    aoe = min_aoe_k(poses[..., 2], fut[..., 2]).numpy()
    floor_ade = min_ade_k(rec[:, None, :, :2], fut[..., :2]).numpy()
    floor_aoe = min_aoe_k(rec[:, None, :, 2], fut[..., 2]).numpy()
    ep = wins.episode.numpy()
    tracks = sorted(set(ep.tolist()))
    per_ade = [float(ade[ep == e].mean()) for e in tracks]
    per_aoe = [float(aoe[ep == e].mean()) for e in tracks]
    (ma, sa), (mo, so), (mt, stt) = mean_std(per_ade), mean_std(per_aoe), mean_std(times)
    return {
        "windows": len(wins), "tracks": len(tracks), "episodes": eps, "K": samples,
        "minADE_K": ma, "minADE_K_std": sa, "minAOE_K": mo, "minAOE_K_std": so,
        "minADE_K_per_track": per_ade, "minAOE_K_per_track": per_aoe,
        "sample_time_s": mt, "sample_time_s_std": stt,
        "recorded_actions_ADE": float(floor_ade.mean()), "recorded_actions_AOE": float(floor_aoe.mean()),
    }


# --------------------------------------------------------------------------- copilot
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
    guided: bool = False, guidance: Any = None, seed: int = 0, latent_cache: Path = Path("runs/latent_cache"),
    dynamics: Any = None, progress: bool = False,
) -> dict[str, Any]:
    """The copilot's F1 of unsafe-plan detection, collision and off-road rates, plan time (module docstring).

    ``guided=True`` (diffusion copilots only) draws the safety-guided plan of
    :func:`dsafe_agents.handover.guided_plan` at ρ = 1 with ``guidance`` (a ``GuidanceConfig``);
    otherwise ``policy.sample``.
    """
    import gymnasium as gym
    from tqdm import tqdm

    import dsafe_env  # noqa: F401  (registers the envs)
    from dsafe_agents.data.store import episode_ranges
    from dsafe_agents.data.windows import WindowDataset
    from dsafe_agents.dynamics import BicycleModel
    from dsafe_agents.risk import horizon_certificate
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
    env = gym.make(root.attrs.get("env_id", "DSafeCarRacing-v0"), **dict(root.attrs.get("env_kwargs", {}) or {}))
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
                if guided:
                    from dsafe_agents.handover import guided_plan

                    plan, _ = guided_plan(policy, win, state, u.certificate, dyn, 1.0, None, guidance, prev, g, 1)
                    plan = plan[0].detach()
                else:
                    plan = policy.sample(win, n=1, generator=g)[0]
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
