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
   A late or missed trigger is a crash, an early one or a false alarm a few
   seconds of copilot control that is handed back, so the default ranks
   detection in time first and counts an early trigger as a detection
   (``"timely"`` counts it as a miss).
"""

from __future__ import annotations

import itertools
import json
import os
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from dsafe_agents import configuration
from dsafe_agents.controller import SharedAutonomyConfig
from dsafe_agents.evaluation.workers import model_pool, worker_models
from dsafe_agents.trigger import RiskTrigger, TriggerConfig
from dsafe_env.kinematics import CONTROL_PERIOD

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
        assist: the shared-autonomy settings of the drives (``method`` is ``human_only`` and the trigger scores
            whole plans; its ``trigger.num_samples``, ``sampler`` and ``t_exec`` are the ones calibrated for).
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
    assist: SharedAutonomyConfig = field(default_factory=SharedAutonomyConfig)
    workers: int = 2
    objective: str = "in_time"

    def __post_init__(self) -> None:
        self.drivers, self.horizons, self.thresholds = tuple(self.drivers), tuple(self.horizons), tuple(self.thresholds)
        self.consecutive, self.warmups = tuple(self.consecutive), tuple(self.warmups)
        self.margins, self.inaction = tuple(self.margins), tuple(bool(x) for x in self.inaction)
        if isinstance(self.assist, dict):
            self.assist = SharedAutonomyConfig.from_dict(self.assist)
        for name in ("episodes", "max_steps", "workers"):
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
        return configuration.to_dict(self)

    @property
    def drive_assist(self) -> SharedAutonomyConfig:
        """The drives' settings: the human drives alone while the trigger scores whole plans."""
        return self.assist.override({"method": "human_only", "trigger.kind": "risk", "trigger.risk.horizon": None})

    def trigger(self, **setting: Any) -> TriggerConfig:
        """The risk trigger of one grid setting (``horizon``, ``threshold``, ``consecutive``, ``warmup``, ...)."""
        return configuration.with_overrides(self.assist.trigger, {"kind": "risk", **trigger_overrides(setting)})


TRIGGER_FIELDS = ("horizon", "threshold", "consecutive", "warmup", "margin", "inaction")
RISK_FIELDS = ("horizon", "threshold", "margin", "inaction")  # the others are the trigger's own


def trigger_overrides(setting: dict[str, Any]) -> dict[str, Any]:
    """A grid setting as dotted overrides of the ``trigger`` section (the risk fields under ``risk.``)."""
    return {(f"risk.{k}" if k in RISK_FIELDS else k): v for k, v in setting.items()}


def trigger_tree(setting: dict[str, Any]) -> dict[str, Any]:
    """A grid setting as a partial ``trigger`` tree: what ``config.json`` holds for ``--config``."""
    return {"kind": "risk", **{k: v for k, v in setting.items() if k not in RISK_FIELDS},
            "risk": {k: setting[k] for k in RISK_FIELDS if k in setting}}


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
    assist = config.drive_assist
    env = SharedAutonomyWrapper(gym.make("DSafeCarRacing-v0", max_episode_steps=config.max_steps), ev, cp, dyn,
                                config=assist)
    drv = make_driver(driver)
    obs, info = env.reset(seed=seed)
    drv.reset(env, seed=seed)
    cert = env.unwrapped.certificate
    cols = np.asarray(config.horizons) - 1
    steps, minv, held, failure = [], [], [], None
    for t in range(config.max_steps):
        replan = t % assist.t_exec == 0
        state, prev = obs["state"], info.get("executed_action")  # what this replan's rollouts start from
        action = drv.act(obs, info)
        obs, _, term, trunc, info = env.step(action)
        assessment = env.controller.last_assessment
        if replan and assessment is not None:
            with torch.no_grad():
                v = cert.value_torch(assessment.positions)  # (N, T)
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
    n = int(assist.trigger.num_samples)
    return {"driver": driver, "seed": int(seed), "failure": failure, "steps": np.asarray(steps, dtype=np.int64),
            "minv": np.asarray(minv, dtype=np.float32).reshape(-1, n, len(cols)),
            "held": np.asarray(held, dtype=np.float32).reshape(-1, len(cols))}


def risk_trace(drive: dict[str, Any], horizon_index: int, trigger: RiskTrigger) -> np.ndarray:
    """The trigger's risk score (Eq. 4, its margin and inaction check) at every replan of a recorded drive."""
    return trigger.scores(drive["minv"][:, :, horizon_index], drive["held"][:, horizon_index])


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


def score_setting(drives: list[dict[str, Any]], horizon_index: int, trigger: TriggerConfig, config: CalibrationConfig,
                  risks: list[np.ndarray] | None = None) -> dict[str, Any]:
    """Outcome counts, rates, Youden's J and the mean lead time of one trigger setting on the drives.

    ``horizon_index``: the column of the drives' certificates for ``trigger.risk.horizon``. ``risks``: the drives'
    :func:`risk_trace` for this horizon, margin and inaction check, if already computed.
    """
    counts = dict.fromkeys(("timely", "early", "late", "missed", "alarm", "quiet"), 0)
    leads = []
    rule = RiskTrigger(trigger)
    if risks is None:
        risks = [risk_trace(d, horizon_index, rule) for d in drives]
    for d, risk in zip(drives, risks, strict=True):
        trig = rule.replay(d["steps"], risk)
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
        scorer = RiskTrigger(config.trigger(horizon=int(h), margin=float(m), inaction=bool(inact)))
        risks = [risk_trace(d, j, scorer) for d in drives]
        for eta, c, w in itertools.product(config.thresholds, config.consecutive, config.warmups):
            setting = {"horizon": int(h), "threshold": float(eta), "consecutive": int(c), "warmup": int(w),
                       "margin": float(m), "inaction": bool(inact)}
            res = score_setting(drives, j, config.trigger(**setting), config, risks=risks)
            rows.append({**setting, **res})
    if config.objective == "youden":
        rows.sort(key=lambda r: (-r["J"], r["alarm"], r["early"], -r["horizon"], r["margin"], r["inaction"]))
    else:  # ties keep the grid's order (shorter warm-up first)
        detected = (lambda r: r["timely"] + r["early"]) if config.objective == "in_time" else (lambda r: r["timely"])
        rows.sort(key=lambda r: (-detected(r), r["alarm"], r["early"], r["missed"], -r["horizon"], r["margin"],
                                 r["inaction"]))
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


def _drive_key(config: CalibrationConfig) -> str:
    """What the recorded drives depend on: a cache of drives is reused only when this matches."""
    a = config.drive_assist
    keys = {"drivers": list(config.drivers), "episodes": config.episodes, "seed": config.seed,
            "max_steps": config.max_steps, "num_samples": a.trigger.num_samples, "sampler": configuration.to_dict(
                a.sampler), "t_exec": a.t_exec, "horizons": list(config.horizons), "record": 3}
    return json.dumps(keys, sort_keys=True)


def load_or_record_drives(config: CalibrationConfig, models: tuple[Any, Any, Any], cache: Path,
                          progress: bool = True) -> tuple[list[dict[str, Any]], float | None]:
    """The validation drives, from ``cache`` (``drives.npz``) when it holds the same drives, else recorded.

    Returns the drives and the seconds spent recording them (None when reused). The cache is written atomically.
    """
    key = _drive_key(config)
    if cache.exists():
        z = np.load(cache, allow_pickle=False)
        if "key" in z and str(z["key"]) == key:
            meta = json.loads(str(z["meta"]))
            return [{**m, "steps": z[f"steps_{i}"], "minv": z[f"minv_{i}"], "held": z[f"held_{i}"]}
                    for i, m in enumerate(meta)], None
    t0 = time.perf_counter()
    drives = record_drives(config, models, progress=progress)
    wall = time.perf_counter() - t0
    arrays = {f"{k}_{i}": d[k] for i, d in enumerate(drives) for k in ("steps", "minv", "held")}
    meta = [{k: d[k] for k in ("driver", "seed", "failure")} for d in drives]
    cache.parent.mkdir(parents=True, exist_ok=True)
    tmp = cache.with_name(f".{cache.stem}.tmp.npz")
    np.savez_compressed(tmp, key=np.array(key), meta=np.array(json.dumps(meta)), **arrays)
    os.replace(tmp, cache)
    return drives, wall


def paper_row(rows: list[dict[str, Any]], config: CalibrationConfig) -> dict[str, Any] | None:
    """The grid row of the paper's setting (the longest horizon, η = 0.5, no persistence, margin or inaction)."""
    paper = TriggerConfig.paper()
    return next((r for r in rows if r["horizon"] == max(config.horizons) and r["threshold"] == paper.risk.threshold
                 and r["consecutive"] == paper.consecutive and r["warmup"] == paper.warmup
                 and r["margin"] == paper.risk.margin and r["inaction"] == paper.risk.inaction), None)


def calibrate(config: CalibrationConfig, models: tuple[Any, Any, Any], out: Path, progress: bool = True,
              ) -> dict[str, Any]:
    """Record (or reuse) the drives, replay the grid and write the outcome into ``out``.

    Writes ``drives.npz``, ``grid.csv``, ``trigger.json`` (the chosen setting, its scores, the paper's, the
    config and the drives) and ``config.json`` (the chosen trigger as a partial configuration tree, for
    ``--config`` and ``dsafe ship``). Returns the ``trigger.json`` document.
    """
    import csv

    drives, wall = load_or_record_drives(config, models, out / "drives.npz", progress)
    rows = grid_search(drives, config)
    best = rows[0]
    with open(out / ".grid.csv.tmp", "w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=list(best))
        w.writeheader()
        w.writerows(rows)
    os.replace(out / ".grid.csv.tmp", out / "grid.csv")
    setting = {k: best[k] for k in TRIGGER_FIELDS}
    doc = {"setting": setting, "scores": best, "paper_setting_scores": paper_row(rows, config),
           "config": config.to_dict(), "drives": [{k: d[k] for k in ("driver", "seed", "failure")} for d in drives],
           "drive_wall_s": None if wall is None else round(wall, 1), "drives_reused": wall is None, "rows": rows}
    for name, content in (("trigger.json", {k: v for k, v in doc.items() if k != "rows"}),
                          ("config.json", {"trigger": trigger_tree(setting)})):
        tmp = out / f".{name}.tmp"
        tmp.write_text(json.dumps(content, indent=1) + "\n")
        os.replace(tmp, out / name)
    return doc
