"""Calibrating a trigger on validation drives: its trade-off curve and the operating point that is shipped.

A trigger trades false takeovers against prevented failures through one parameter (its *threshold*:
the recoverability trigger's lookahead, the risk trigger's η). For each value of it, every validation
drive runs alone and assisted (:mod:`dsafe_agents.evaluation.drives`, closed loop), and the point of the
curve is

* the false-takeover rate: the share of drives whose driver alone never fails that see a takeover (the
  assisted drive is the drive alone until its first takeover, so such a drive stops there);
* the prevented rate: the share of the drives whose driver alone fails that the assisted drive gets
  through without a failure;
* the share of those failures announced at least 0.5 s ahead, and the median lead time.

The chosen point is the one of the *calibrated* curve that prevents the most failures while its
false-takeover rate stays within ``false_takeover_budget`` (ties: fewer false takeovers, then the earlier
trigger). The validation seeds are disjoint from the datasets' (1000+, 2000+), the development seeds
(60000+) and the benchmark's (100000+).
"""

from __future__ import annotations

import dataclasses
import json
import os
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from dsafe_agents import configuration
from dsafe_agents.controller import SharedAutonomyConfig
from dsafe_agents.evaluation.drives import LEAD_GOAL, DrivesConfig, drive_job, join_runs
from dsafe_agents.evaluation.sweeps import SweepOptions, run_sweep

CALIBRATION_DRIVERS = ("expert", "human:careful", "human:average", "human:novice", "human:distracted")
PAPER_TRIGGER = {"trigger.kind": "risk", "trigger.risk.samples": 15, "trigger.risk.horizon": None,
                 "margin.risk": 0.0, "trigger.risk.inaction": False}


@dataclass(frozen=True)
class Curve:
    """One trigger's curve: ``base`` (dotted overrides) selects it, ``parameter`` takes each of ``values``.

    Attributes:
        name: a label (``"recoverability"``, ``"paper"``).
        base: dotted overrides of the shared-autonomy config that select the trigger.
        parameter: the dotted field varied along the curve (the trigger's threshold).
        values: the values it takes, in order.
    """

    name: str
    base: dict[str, Any]
    parameter: str
    values: tuple[Any, ...]

    def config(self, assist: SharedAutonomyConfig, value: Any) -> SharedAutonomyConfig:
        """``assist`` with this curve's trigger at ``value``."""
        return assist.override({**self.base, self.parameter: value})


RECOVERABILITY = Curve("recoverability", {"trigger.kind": "recoverability"}, "trigger.recovery.lookahead",
                       (0, 1, 2, 3, 4, 5))
PAPER = Curve("paper", PAPER_TRIGGER, "trigger.risk.threshold", (0.5, 0.7, 0.9))


@dataclass
class CalibrationConfig:
    """Settings of ``dsafe calibrate-trigger``.

    Attributes:
        drivers: driver specs of the validation drives (the benchmark's held-out ``aggressive`` preset is not
            among them).
        episodes: track seeds per driver.
        seed: first validation track seed.
        max_steps: steps of a drive (10 Hz).
        curves: the triggers' curves; the first one is calibrated, the others are drawn beside it.
        false_takeover_budget: the largest false-takeover rate the chosen point may have, in [0, 1].
        workers: worker processes.
        assist: the shared-autonomy settings of the assisted drives (each curve overrides its trigger).
    """

    drivers: tuple[str, ...] = CALIBRATION_DRIVERS
    episodes: int = 12
    seed: int = 50_000
    max_steps: int = 400
    curves: tuple[Curve, ...] = (RECOVERABILITY, PAPER)
    false_takeover_budget: float = 0.05
    workers: int = 2
    assist: SharedAutonomyConfig = field(default_factory=SharedAutonomyConfig)

    def __post_init__(self) -> None:
        if isinstance(self.assist, dict):
            self.assist = SharedAutonomyConfig.from_dict(self.assist)
        self.drivers = tuple(self.drivers)
        self.curves = tuple(self.curves)
        if not self.curves or any(not c.values for c in self.curves):
            raise ValueError("at least one curve with at least one value is needed")
        for c in self.curves:
            for v in c.values:
                c.config(self.assist, v)  # a bad value is named before anything runs
        if not 0 <= self.false_takeover_budget <= 1:
            raise ValueError(f"false_takeover_budget must be in [0, 1], got {self.false_takeover_budget!r}")
        self.drives(self.assist)  # validates drivers, episodes, max_steps, workers

    def drives(self, assist: SharedAutonomyConfig) -> DrivesConfig:
        """The drives' settings with ``assist``."""
        return DrivesConfig(drivers=self.drivers, episodes=self.episodes, seed=self.seed, max_steps=self.max_steps,
                            workers=self.workers, assist=assist)

    def to_dict(self) -> dict[str, Any]:
        return configuration.to_dict(self)


def curve_points(config: CalibrationConfig, models: tuple[Any, Any, Any], options: SweepOptions | None = None,
                 ) -> list[dict[str, Any]]:
    """Every point of every curve: its false-takeover and prevented rates (module docstring)."""
    opts = options or SweepOptions.for_workers(config.workers)
    seeds = [config.seed + i for i in range(config.episodes)]
    base = config.drives(config.assist)
    alone_jobs = [(("alone", d, s), (d, s, base, False, False)) for d in config.drivers for s in seeds]
    alone = run_sweep(drive_job, alone_jobs, models, _store_part(opts, "alone"), config=config, desc="drives alone")
    jobs = [((c.name, i, d, s), (d, s, config.drives(c.config(config.assist, v)), True,
                                 alone[("alone", d, s)]["failure_step"] is None))
            for c in config.curves for i, v in enumerate(c.values) for d in config.drivers for s in seeds]
    assisted = run_sweep(drive_job, jobs, models, _store_part(opts, "assisted"), config=config,
                         desc="calibration drives")
    rows = []
    for c in config.curves:
        for i, v in enumerate(c.values):
            recs = [join_runs(alone[("alone", d, s)], assisted[(c.name, i, d, s)]) for d in config.drivers
                    for s in seeds]
            rows.append({"curve": c.name, "parameter": c.parameter, "value": v, **point(recs)})
    return rows


def _store_part(options: SweepOptions, part: str) -> SweepOptions:
    """The options with the store's sub-folder for one part of a sweep."""
    return options if options.store is None else dataclasses.replace(options, store=Path(options.store) / part)


def point(records: list[dict[str, Any]]) -> dict[str, Any]:
    """One curve point from its drives' records."""
    fine = [r for r in records if not r["needed"]]
    needed = [r for r in records if r["needed"]]
    leads = [r["lead_time_s"] for r in needed if r["lead_time_s"] is not None]
    return {
        "fine": len(fine), "needed": len(needed),
        "false_takeovers": sum(r["false_takeover"] for r in fine),
        "false_takeover_rate": sum(r["false_takeover"] for r in fine) / len(fine) if fine else 0.0,
        "prevented": sum(r["prevented"] for r in needed),
        "prevented_rate": sum(r["prevented"] for r in needed) / len(needed) if needed else 1.0,
        "announced_in_time": sum(lead >= LEAD_GOAL - 1e-9 for lead in leads),
        "lead_median_s": float(np.median(leads)) if leads else None,
    }


def choose(rows: list[dict[str, Any]], curve: str, budget: float) -> dict[str, Any]:
    """The operating point of ``curve``: the most prevented failures within the false-takeover budget.

    Ties go to fewer false takeovers, then to the earlier trigger (more lead time). When no point is within
    the budget, the one with the fewest false takeovers is chosen.
    """
    mine = [r for r in rows if r["curve"] == curve]
    within = [r for r in mine if r["false_takeover_rate"] <= budget + 1e-12]
    if not within:
        return min(mine, key=lambda r: (r["false_takeover_rate"], -r["prevented_rate"]))
    return max(within, key=lambda r: (r["prevented_rate"], -r["false_takeover_rate"], r["lead_median_s"] or 0.0))


def calibrate(config: CalibrationConfig, models: tuple[Any, Any, Any], out: Path,
              options: SweepOptions | None = None) -> dict[str, Any]:
    """Run the curves, choose the first curve's operating point and write the outcome into ``out``.

    Writes ``trigger.json`` (every point, the chosen one, the config) and ``config.json`` (the chosen trigger
    as a partial configuration tree, for ``--config`` and ``dsafe ship``). Returns the ``trigger.json`` document.
    """
    rows = curve_points(config, models, options)
    calibrated = config.curves[0]
    best = choose(rows, calibrated.name, config.false_takeover_budget)
    tree = configuration.to_dict(calibrated.config(config.assist, best["value"]).trigger)
    doc = {"chosen": best, "rows": rows, "config": config.to_dict()}
    out.mkdir(parents=True, exist_ok=True)
    for name, content in (("trigger.json", doc), ("config.json", {"trigger": tree})):
        tmp = out / f".{name}.tmp"
        tmp.write_text(json.dumps(content, indent=1, default=str) + "\n")
        os.replace(tmp, out / name)
    return doc


def replace_values(curve: Curve, values: tuple[Any, ...]) -> Curve:
    """``curve`` with other parameter values."""
    return dataclasses.replace(curve, values=tuple(values))
