"""Calibrating the risk trigger (Eq. 3-4) on validation drives, before any benchmark.

The paper fixes η = 0.5 and scores the whole t_pred = 30 plan. On this
simulator the evaluator's open-loop samples of noisy human drivers leave the
road within 3 s far more often than the closed-loop humans do (measured in
``docs/results.md``), so the trigger's horizon, threshold, persistence and
warm-up are chosen here from data instead of being assumed:

1. Drivers of D_eval's presets (and the expert, who never fails) drive
   unassisted on validation track seeds, disjoint from the training seeds and
   from the benchmark's. At every replanning instant the wrapper
   (``method="human_only"``) samples the evaluator's N plans; their surrogate
   rollouts give each plan's certificate for every horizon at once (Eq. 3 with
   a running minimum over the rollout), and so does the human's current
   command held (the inaction hypothesis). The first failure (V <= 0 or a
   collision) ends the drive.
2. Offline, every setting ``(horizon, η, consecutive replans, warm-up, margin,
   inaction)`` of the grid is replayed on those traces. A failing drive is *timely* when the first
   trigger comes between ``max_lead`` and ``min_lead`` seconds before the failure,
   *early* before that, *late* after it, and *missed* without a trigger
   before the failure; a trigger on a drive without failure is a *false alarm*.
3. The chosen setting maximises the objective: ``"in_time"`` (default) the
   fraction of failures announced at least ``min_lead`` ahead (timely or
   early), ties going to fewer false alarms, then fewer early triggers;
   ``"timely"`` the fraction announced ``min_lead``-``max_lead`` ahead, ties
   the same way; ``"youden"`` J = P(timely | failure) - P(alarm | no failure).
   On the shipped models J picks a trigger that is quiet on safe drives but
   fires 0.15 s before the failure (9 % handover success in the benchmark,
   ``docs/guidance.md``). A late or missed trigger is a crash, an early one or
   a false alarm a few seconds of copilot control that is handed back, so the
   default ranks detection in time first and counts an early trigger as a
   detection (``"timely"`` counted it as a miss).
"""

from __future__ import annotations

import itertools
from dataclasses import asdict, dataclass
from typing import Any

import numpy as np

from dsafe_agents.evaluation.workers import model_pool, worker_models
from dsafe_agents.wrapper import CONTROL_PERIOD, SharedAutonomyConfig

OBJECTIVES = ("in_time", "timely", "youden")
CALIBRATION_DRIVERS = ("expert", "human:careful", "human:average", "human:novice", "human:distracted")


@dataclass
class CalibrationConfig:
    """Settings of ``dsafe calibrate-trigger``.

    Attributes:
        drivers: driver specs of the validation drives (``make_driver`` names); the benchmark's held-out
            ``aggressive`` preset is not among them.
        episodes: track seeds per driver.
        seed: first validation track seed (the datasets use 1000+ and 2000+, the benchmark 100000+).
        max_steps: step limit of a drive (10 Hz).
        horizons: risk horizons (steps, at most the evaluator's t_pred) to replay.
        thresholds: η values to replay, each in (0, 1).
        consecutive: numbers of consecutive risky replans before a trigger.
        warmups: warm-up steps (no trigger before them).
        margins: risk margins to replay (world units, >= 0; ``RiskConfig.margin``).
        inaction: whether to replay with and/or without the held-command check (``RiskConfig.inaction``).
        min_lead: a trigger closer than this to the failure (s) is late: the copilot has no room left.
        max_lead: a trigger further than this before the failure (s) is early: nothing was wrong yet.
        num_samples: N evaluator samples per replan (paper 15).
        sampler_steps: strided reverse steps of the evaluator (``None``: the full chain).
        t_exec: steps between replans (the wrapper's default, 1).
        workers: worker processes.
        objective: ``"in_time"``, ``"timely"`` or ``"youden"`` (module docstring).
    """

    drivers: tuple[str, ...] = CALIBRATION_DRIVERS
    episodes: int = 8
    seed: int = 50_000
    max_steps: int = 400
    horizons: tuple[int, ...] = (5, 8, 10, 12, 15, 20, 30)
    thresholds: tuple[float, ...] = (0.3, 0.4, 0.5, 0.6, 0.7, 0.8, 0.9)
    consecutive: tuple[int, ...] = (1, 2, 3)
    warmups: tuple[int, ...] = (0, 10, 20)
    margins: tuple[float, ...] = (0.0, 1.5)
    inaction: tuple[bool, ...] = (False, True)
    min_lead: float = 0.3
    max_lead: float = 3.0
    num_samples: int = 15
    sampler_steps: int | None = 10
    t_exec: int = SharedAutonomyConfig.t_exec
    workers: int = 2
    objective: str = "in_time"

    def __post_init__(self) -> None:
        self.drivers, self.horizons, self.thresholds = tuple(self.drivers), tuple(self.horizons), tuple(self.thresholds)
        self.consecutive, self.warmups = tuple(self.consecutive), tuple(self.warmups)
        self.margins, self.inaction = tuple(self.margins), tuple(bool(x) for x in self.inaction)
        for name in ("episodes", "max_steps", "num_samples", "t_exec", "workers"):
            v = getattr(self, name)
            if isinstance(v, bool) or int(v) != v or v < 1:
                raise ValueError(f"{name} must be an integer >= 1, got {v!r}")
        if not self.drivers:
            raise ValueError("at least one driver is needed")
        if not self.horizons or any(int(h) != h or h < 1 for h in self.horizons):
            raise ValueError(f"horizons must be integers >= 1, got {self.horizons!r}")
        if not self.thresholds or any(not 0 < e < 1 for e in self.thresholds):
            raise ValueError(f"thresholds must lie in (0, 1), got {self.thresholds!r}")
        if not self.consecutive or any(int(c) != c or c < 1 for c in self.consecutive):
            raise ValueError(f"consecutive must be integers >= 1, got {self.consecutive!r}")
        if not self.warmups or any(int(w) != w or w < 0 for w in self.warmups):
            raise ValueError(f"warmups must be integers >= 0, got {self.warmups!r}")
        if not self.margins or any(not m >= 0 for m in self.margins):
            raise ValueError(f"margins must be >= 0 world units, got {self.margins!r}")
        if not self.inaction:
            raise ValueError("inaction must list at least one of False, True")
        if self.objective not in OBJECTIVES:
            raise ValueError(f"objective must be one of {OBJECTIVES}, got {self.objective!r}")
        if not 0 <= self.min_lead < self.max_lead:
            raise ValueError(f"need 0 <= min_lead < max_lead, got {self.min_lead!r} and {self.max_lead!r}")

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)


TRIGGER_FIELDS = ("risk_horizon", "risk_threshold", "trigger_replans", "warmup_steps", "risk_margin", "risk_inaction")
_REQUIRED_FIELDS = TRIGGER_FIELDS[:4]  # a trigger.json from before the margin and inaction options lacks the rest


def load_trigger(path: Any) -> dict[str, Any]:
    """A ``trigger.json`` of ``dsafe calibrate-trigger``; ``ValueError`` naming the file if it is not one."""
    import json
    from pathlib import Path

    try:
        doc = json.loads(Path(path).read_text())
        setting = doc["setting"]
        missing = [k for k in _REQUIRED_FIELDS if k not in setting]
    except (OSError, ValueError, KeyError, TypeError) as e:
        raise ValueError(f"{path}: not a trigger.json of `dsafe calibrate-trigger` ({e})") from e
    if missing:
        raise ValueError(f"{path}: its setting lacks {missing}")
    return doc


def record_drive(driver: str, seed: int, models: tuple[Any, Any, Any], config: CalibrationConfig) -> dict[str, Any]:
    """One unassisted validation drive: the plans' certificates per replan and horizon, and the first failure.

    Returns ``{"driver", "seed", "failure", "steps" (R,), "minv" (R, N, H), "held" (R, H)}`` where
    ``minv[r, i, j]`` is the lowest V of sampled plan ``i``'s first ``horizons[j]`` surrogate positions
    (Eq. 3) and ``held[r, j]`` the same for the human's current command held.
    """
    import gymnasium as gym
    import torch

    import dsafe_env  # noqa: F401
    from dsafe_agents.drivers import make_driver
    from dsafe_agents.risk import held_plan, rollout_positions
    from dsafe_agents.wrapper import SharedAutonomyWrapper

    ev, cp, dyn = models
    t_pred = int(ev.config.t_pred)
    if max(config.horizons) > t_pred:
        raise ValueError(f"horizon {max(config.horizons)} exceeds the evaluator's t_pred={t_pred}")
    assist = SharedAutonomyConfig(method="human_only", num_samples=config.num_samples, risk_horizon=None,
                                  sampler_steps=config.sampler_steps, t_exec=config.t_exec)
    env = SharedAutonomyWrapper(gym.make("DSafeCarRacing-v0", max_episode_steps=config.max_steps), ev, cp, dyn,
                                config=assist)
    drv = make_driver(driver)
    obs, info = env.reset(seed=seed)
    drv.reset(env, seed=seed)
    cert = env.unwrapped.certificate
    cols = np.asarray(config.horizons) - 1
    steps, minv, held, failure = [], [], [], None
    for t in range(config.max_steps):
        replan = t % config.t_exec == 0
        state, prev = obs["state"], info.get("executed_action")  # what this replan's rollouts start from
        action = drv.act(obs, info)
        obs, _, term, trunc, info = env.step(action)
        if replan and env.last_assessment is not None:
            with torch.no_grad():
                v = cert.value_torch(env.last_assessment.positions)  # (N, T)
                vh = cert.value_torch(rollout_positions(dyn, state, held_plan(action, t_pred), prev))  # (1, T)
            steps.append(t)
            minv.append(torch.cummin(v, dim=-1).values.numpy()[:, cols])
            held.append(torch.cummin(vh, dim=-1).values.numpy()[0, cols])
        if info["sdf"] <= 0 or info["collision"]:
            failure = t
            break
        if term or trunc:
            break
    env.close()
    n = int(config.num_samples)
    return {"driver": driver, "seed": int(seed), "failure": failure, "steps": np.asarray(steps, dtype=np.int64),
            "minv": np.asarray(minv, dtype=np.float32).reshape(-1, n, len(cols)),
            "held": np.asarray(held, dtype=np.float32).reshape(-1, len(cols))}


def risk_trace(drive: dict[str, Any], horizon_index: int, margin: float, inaction: bool) -> np.ndarray:
    """The risk score (Eq. 4, with ``margin`` and the inaction check of ``RiskConfig``) at every replan."""
    risk = (drive["minv"][:, :, horizon_index] <= margin).mean(axis=1)
    if inaction:
        risk = np.where(drive["held"][:, horizon_index] <= margin, 1.0, risk)
    return risk


def first_trigger(steps: np.ndarray, risk: np.ndarray, threshold: float, consecutive: int, warmup: int) -> int | None:
    """Step of the first trigger: ``consecutive`` replans in a row above ``threshold``, none before ``warmup``."""
    above = np.asarray(risk) > threshold
    if len(above) != len(steps):
        raise ValueError(f"steps and risk differ in length: {len(steps)} and {len(above)}")
    run_sum = np.concatenate([[0], np.cumsum(above)])
    idx = np.arange(len(above))
    lo = np.maximum(idx + 1 - consecutive, 0)
    ok = (run_sum[idx + 1] - run_sum[lo] >= consecutive) & (np.asarray(steps) >= warmup)
    hit = np.flatnonzero(ok)
    return int(steps[hit[0]]) if len(hit) else None


def classify(trigger: int | None, failure: int | None, min_lead: float, max_lead: float) -> str:
    """``timely`` / ``early`` / ``late`` / ``missed`` for a failing drive, ``alarm`` / ``quiet`` otherwise."""
    if failure is None:
        return "quiet" if trigger is None else "alarm"
    if trigger is None or trigger > failure:
        return "missed"
    lead = (failure - trigger) * CONTROL_PERIOD
    if lead < min_lead:
        return "late"
    return "early" if lead > max_lead else "timely"


def score_setting(drives: list[dict[str, Any]], horizon_index: int, threshold: float, consecutive: int,
                  warmup: int, config: CalibrationConfig, margin: float = 0.0, inaction: bool = False,
                  risks: list[np.ndarray] | None = None) -> dict[str, Any]:
    """Outcome counts, rates, Youden's J and the mean lead time of one trigger setting on the drives.

    ``risks``: the drives' :func:`risk_trace` for this horizon, margin and inaction, if already computed.
    """
    counts = dict.fromkeys(("timely", "early", "late", "missed", "alarm", "quiet"), 0)
    leads = []
    if risks is None:
        risks = [risk_trace(d, horizon_index, margin, inaction) for d in drives]
    for d, risk in zip(drives, risks, strict=True):
        trig = first_trigger(d["steps"], risk, threshold, consecutive, warmup)
        kind = classify(trig, d["failure"], config.min_lead, config.max_lead)
        counts[kind] += 1
        if kind in ("timely", "early", "late"):
            leads.append((d["failure"] - trig) * CONTROL_PERIOD)
    n_fail = counts["timely"] + counts["early"] + counts["late"] + counts["missed"]
    n_safe = counts["alarm"] + counts["quiet"]
    tpr = counts["timely"] / n_fail if n_fail else 0.0
    fpr = counts["alarm"] / n_safe if n_safe else 0.0
    return {**counts, "failing": n_fail, "safe": n_safe, "timely_rate": tpr, "alarm_rate": fpr, "J": tpr - fpr,
            "lead_mean_s": float(np.mean(leads)) if leads else None}


def grid_search(drives: list[dict[str, Any]], config: CalibrationConfig) -> list[dict[str, Any]]:
    """Every setting of the grid, best first under ``config.objective`` (module docstring)."""
    rows = []
    for (j, h), m, inact in itertools.product(enumerate(config.horizons), config.margins, config.inaction):
        risks = [risk_trace(d, j, m, inact) for d in drives]
        for eta, c, w in itertools.product(config.thresholds, config.consecutive, config.warmups):
            res = score_setting(drives, j, eta, c, w, config, risks=risks)
            rows.append({"risk_horizon": int(h), "risk_threshold": float(eta), "trigger_replans": int(c),
                         "warmup_steps": int(w), "risk_margin": float(m), "risk_inaction": bool(inact), **res})
    if config.objective == "youden":
        rows.sort(key=lambda r: (-r["J"], r["alarm"], r["early"], -r["risk_horizon"], r["risk_margin"],
                                 r["risk_inaction"]))
    else:  # ties keep the grid's order (shorter warm-up first)
        detected = (lambda r: r["timely"] + r["early"]) if config.objective == "in_time" else (lambda r: r["timely"])
        rows.sort(key=lambda r: (-detected(r), r["alarm"], r["early"], r["missed"], -r["risk_horizon"],
                                 r["risk_margin"], r["risk_inaction"]))
    return rows


def _job(args: tuple[str, int, CalibrationConfig]) -> dict[str, Any]:
    driver, seed, config = args
    return record_drive(driver, seed, worker_models(), config)


def record_drives(config: CalibrationConfig, models: tuple[Any, Any, Any], progress: bool = True) -> list[dict]:
    """All validation drives of ``config`` (in parallel with ``workers > 1``), in a fixed order."""
    from tqdm import tqdm

    jobs = [(d, config.seed + i, config) for d in config.drivers for i in range(config.episodes)]
    out = []
    with model_pool(models, config.workers, ordered=True) as run:
        for r in tqdm(run(_job, jobs), total=len(jobs), desc="validation drives", unit="drive", disable=not progress):
            out.append(r)
    return out
