"""Shared autonomy judged on whole drives: each assisted drive against the same driver alone on the same seed.

A drive is ``max_steps`` steps (10 Hz) of one driver on one track seed, or less when the lap is complete
or the car leaves the playfield. It runs twice: alone (the counterfactual) and through the
shared-autonomy controller. A *failure* is the first step at which the car leaves the safe set
(``V <= 0``) or touches an obstacle. Per drive the records say:

* whether the driver alone fails, and when;
* whether the assisted drive fails: a failure the driver alone makes and the assisted drive does not is
  *prevented*; one the assisted drive makes and the driver alone does not is *introduced*;
* the takeovers (the replans at which assistance was triggered), the first one's *lead time* before the
  unassisted failure, and the steps the copilot held authority (any phase but ``human``);
* the progress along the track (the fraction of its tiles visited) alone and assisted.

Until the first takeover an assisted drive is the drive alone, step for step (the same actions on the
same deterministic simulator), so a takeover on a drive that never needed one is a *false takeover*.
:func:`drives_table` is the primary table of ``dsafe benchmark``; Table III over the handovers follows it.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from dsafe_agents import configuration
from dsafe_agents.controller import SharedAutonomyConfig
from dsafe_agents.evaluation.sweeps import SweepOptions, run_sweep
from dsafe_env.kinematics import CONTROL_PERIOD

DRIVERS = ("expert", "human:careful", "human:average", "human:novice", "human:distracted", "human:aggressive")
LEAD_GOAL = 0.5  # s: a failure counts as announced in time when the first takeover is at least this early


@dataclass
class DrivesConfig:
    """Settings of the drives benchmark.

    Attributes:
        drivers: driver specs (``make_driver`` names); the expert and the careful human are the safe drivers.
        episodes: track seeds per driver.
        seed: first track seed; seeds ``seed .. seed + episodes - 1`` for every driver (the default is far
            from the datasets' and the calibration's seeds).
        max_steps: steps of a drive (10 Hz).
        workers: worker processes (1 runs in this process).
        assist: the shared-autonomy settings of the assisted drives.
        env_kwargs: kwargs of ``gym.make("DSafeCarRacing-v0", ...)``.
    """

    drivers: tuple[str, ...] = DRIVERS
    episodes: int = 30
    seed: int = 100_000
    max_steps: int = 400
    workers: int = 2
    assist: SharedAutonomyConfig = field(default_factory=SharedAutonomyConfig)
    env_kwargs: dict[str, Any] = field(default_factory=dict)

    def __post_init__(self) -> None:
        from dsafe_agents.drivers import make_driver

        if isinstance(self.assist, dict):
            self.assist = SharedAutonomyConfig.from_dict(self.assist)
        self.drivers = tuple(self.drivers)
        if not self.drivers:
            raise ValueError("at least one driver is needed")
        for d in self.drivers:
            make_driver(d)  # ValueError naming an unknown driver
        for name in ("episodes", "max_steps", "workers"):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, int) or v < 1:
                raise ValueError(f"{name} must be an integer >= 1, got {v!r}")

    def to_dict(self) -> dict[str, Any]:
        return configuration.to_dict(self)


def _failed(info: dict[str, Any]) -> bool:
    return bool(info["sdf"] <= 0 or info["collision"])


def drive(driver: str, seed: int, config: DrivesConfig, models: tuple[Any, Any, Any] | None = None, *,
          stop_at_takeover: bool = False) -> dict[str, Any]:
    """One drive, alone (``models=None``) or assisted; its record (module docstring).

    ``stop_at_takeover``: end the assisted drive at its first takeover (enough to tell a false takeover).
    """
    import gymnasium as gym

    import dsafe_env  # noqa: F401
    from dsafe_agents.drivers import make_driver
    from dsafe_agents.wrapper import SharedAutonomyWrapper

    env = gym.make("DSafeCarRacing-v0", max_episode_steps=config.max_steps, **config.env_kwargs)
    if models is not None:
        env = SharedAutonomyWrapper(env, *models, config=config.assist)
    human = make_driver(driver)
    obs, info = env.reset(seed=seed)
    human.reset(env, seed=seed)
    failure, takeovers, copilot_steps, speed, steps = None, [], 0, 0.0, 0
    start = time.perf_counter()
    for t in range(config.max_steps):
        obs, _, term, trunc, info = env.step(human.act(obs, info))
        steps, speed = t + 1, speed + float(info["speed"])
        assist = info.get("assist")
        if assist is not None:
            takeovers += [t] if assist["triggered"] else []
            copilot_steps += assist["phase"] != "human"
        if failure is None and _failed(info):
            failure = t
        if term or trunc or (stop_at_takeover and takeovers):
            break
    env.close()
    return {"driver": driver, "seed": int(seed), "assisted": models is not None, "steps": steps,
            "failure_step": failure, "progress": float(info["progress"]), "lap_complete": bool(info["lap_complete"]),
            "mean_speed": speed / max(steps, 1), "takeovers": takeovers, "copilot_steps": int(copilot_steps),
            "wall_s": round(time.perf_counter() - start, 2)}


def drive_job(job: tuple[str, int, DrivesConfig, bool, bool], models: tuple[Any, Any, Any]) -> dict[str, Any]:
    """A sweep's job: ``(driver, seed, config, assisted, stop_at_takeover)`` -> the drive's record."""
    driver, seed, config, assisted, stop = job
    return drive(driver, seed, config, models if assisted else None, stop_at_takeover=stop)


def run_drives(config: DrivesConfig, models: tuple[Any, Any, Any], options: SweepOptions | None = None,
               ) -> list[dict[str, Any]]:
    """Every drive of ``config`` alone and assisted; one record per (driver, seed), the two runs joined.

    ``options``: how the sweep runs (default: ``config.workers`` processes, no store).
    """
    opts = options or SweepOptions.for_workers(config.workers)
    seeds = [config.seed + i for i in range(config.episodes)]
    jobs = [(("alone" if not a else "assisted", d, s), (d, s, config, a, False)) for d in config.drivers
            for s in seeds for a in (False, True)]
    runs = run_sweep(drive_job, jobs, models, opts, config=config, desc="drives")
    return [join_runs(runs[("alone", d, s)], runs[("assisted", d, s)]) for d in config.drivers for s in seeds]


def join_runs(alone: dict[str, Any], assisted: dict[str, Any]) -> dict[str, Any]:
    """One drive's record from its two runs: the outcome against the counterfactual (module docstring)."""
    f_alone, f_assisted = alone["failure_step"], assisted["failure_step"]
    first = assisted["takeovers"][0] if assisted["takeovers"] else None
    lead = None
    if f_alone is not None and first is not None and first <= f_alone:
        lead = (f_alone - first) * CONTROL_PERIOD
    return {
        "driver": alone["driver"], "seed": alone["seed"], "steps": assisted["steps"],
        "needed": f_alone is not None, "failure_alone": f_alone, "failure_assisted": f_assisted,
        "prevented": f_alone is not None and f_assisted is None,
        "introduced": f_alone is None and f_assisted is not None,
        "takeovers": len(assisted["takeovers"]), "first_takeover": first, "lead_time_s": lead,
        "false_takeover": f_alone is None and first is not None,
        "copilot_share": assisted["copilot_steps"] / max(assisted["steps"], 1),
        "progress_alone": alone["progress"], "progress_assisted": assisted["progress"],
        "speed_alone": alone["mean_speed"], "speed_assisted": assisted["mean_speed"],
        "wall_s_assisted": assisted["wall_s"],
    }


def summarise(records: list[dict[str, Any]]) -> dict[str, Any]:
    """The primary figures over ``records`` (one driver's or all)."""
    needed = [r for r in records if r["needed"]]
    fine = [r for r in records if not r["needed"]]
    leads = [r["lead_time_s"] for r in needed if r["lead_time_s"] is not None]
    in_time = [r for r in needed if r["lead_time_s"] is not None and r["lead_time_s"] >= LEAD_GOAL - 1e-9]
    ratio = [r["progress_assisted"] / r["progress_alone"] for r in fine if r["progress_alone"] > 0]
    return {
        "drives": len(records), "needed": len(needed),
        "prevented": sum(r["prevented"] for r in needed), "introduced": sum(r["introduced"] for r in fine),
        "false_takeovers": sum(r["false_takeover"] for r in fine), "fine": len(fine),
        "copilot_share_fine": float(np.mean([r["copilot_share"] for r in fine])) if fine else None,
        "announced_in_time": len(in_time), "lead_median_s": float(np.median(leads)) if leads else None,
        "progress_ratio_fine": float(np.mean(ratio)) if ratio else None,
    }


def _pct(n: int, d: int) -> str:
    return f"{n}/{d} ({100 * n / d:.0f} %)" if d else "–"


def drives_table(records: list[dict[str, Any]]) -> str:
    """The primary table: every drive against the same driver alone on the same seed, per driver and in all."""
    lines = ["| Driver | Drives | Fail alone | Prevented ↑ | Introduced ↓ | False takeovers ↓ | Copilot share, "
             "fine drives ↓ | Announced ≥ 0.5 s ↑ | Lead, median (s) | Progress, fine drives ↑ |",
             "|---|---|---|---|---|---|---|---|---|---|"]
    groups = [(d, [r for r in records if r["driver"] == d]) for d in dict.fromkeys(r["driver"] for r in records)]
    for name, rs in [*groups, ("**all**", records)]:
        s = summarise(rs)
        share = "–" if s["copilot_share_fine"] is None else f"{100 * s['copilot_share_fine']:.1f} %"
        lead = "–" if s["lead_median_s"] is None else f"{s['lead_median_s']:.1f}"
        prog = "–" if s["progress_ratio_fine"] is None else f"{100 * s['progress_ratio_fine']:.0f} %"
        lines.append(f"| {name} | {s['drives']} | {s['needed']} | {_pct(s['prevented'], s['needed'])} | "
                     f"{_pct(s['introduced'], s['drives'])} | {_pct(s['false_takeovers'], s['fine'])} | {share} | "
                     f"{_pct(s['announced_in_time'], s['needed'])} | {lead} | {prog} |")
    return "\n".join(lines)


def write_drives_report(out: Any, records: list[dict[str, Any]], config: DrivesConfig, wall_s: float) -> str:
    """Write ``drives.json``, ``drives.csv`` and ``drives.md`` (the primary table) into ``out``; returns the table."""
    import csv
    import json
    from pathlib import Path

    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    table = drives_table(records)
    seeds = f"{config.seed}..{config.seed + config.episodes - 1}"
    header = (f"`dsafe benchmark` drives: {config.episodes} track seeds ({seeds}) per driver, {config.max_steps} "
              f"steps (10 Hz) each, every drive against the same driver alone; {wall_s / 60:.1f} min\n\n")
    for name, text in (("drives.json", json.dumps(records, indent=1)), ("drives.md", header + table + "\n")):
        tmp = out / f".{name}.tmp"
        tmp.write_text(text)
        tmp.replace(out / name)
    tmp = out / ".drives.csv.tmp"
    with open(tmp, "w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=sorted({k for r in records for k in r}))
        w.writeheader()
        w.writerows(records)
    tmp.replace(out / "drives.csv")
    return table
