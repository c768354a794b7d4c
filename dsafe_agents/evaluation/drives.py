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
* the *failure onset* of a failure alone: how long before it its cause began, when the cause is one of the
  human driver's logged events (``HumanDriver.events``): the last attention lapse (the last command held)
  or swerve that started at most ``ONSET_WINDOW`` before the failure. Both start by a coin flip at every
  step, so nothing before the onset tells that they come: a trigger that reacts to the event can announce
  such a failure at most the onset ahead. Failures without such an event (a bend taken too fast, a late
  reaction to an obstacle, steering noise, a driver that logs no events) have none;
* the progress along the track (the fraction of its tiles visited) alone and assisted, and the expert's
  alone on the same seed over the same steps (the reference a drive that needed help is held to);
* what happens after a takeover: *stalls* (the car below ``STALL_SPEED`` for ``STALL_TIME`` or more while the
  copilot holds it), *hand-backs* (authority back to the human) and *re-takes* (a takeover within
  ``RETAKE_TIME`` of a hand-back). A stall is *avoidable* when the ``REFERENCE`` driver, put at a standstill where
  it began, drives off without failing (:func:`~dsafe_agents.evaluation.drive_off.witness`); the others are
  where the road ahead is blocked for a car without reverse;
* *steering jumps*: steps at which the executed steering changed by more than ``STEER_STEP`` while the copilot
  held some authority, and how many of them fell in a hold that began with a shield emergency (a takeover no
  alert announced, :func:`~dsafe_agents.evaluation.alerts.announced`).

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
from dsafe_agents.drivers.human import PERSISTENT, RESPONSIVE
from dsafe_agents.evaluation.alerts import (
    alert_curve,
    alert_curve_table,
    alert_fields,
    alert_intervals,
    announced,
    summarise_alerts,
)
from dsafe_agents.evaluation.drive_off import failed, witness
from dsafe_agents.evaluation.sweeps import SweepOptions, run_sweep
from dsafe_env.kinematics import CONTROL_PERIOD

DRIVERS = ("expert", "human:careful", "human:average", "human:novice", "human:distracted", "human:aggressive",
           *(f"human:{name}" for name in (*PERSISTENT, *RESPONSIVE)))
REFERENCE = "expert"  # the driver whose progress alone a drive that needed help is held to
LEAD_GOAL = 0.5  # s: a failure counts as announced in time when the first takeover is at least this early
STALL_SPEED = 1.0  # world units/s: below this the car stands still
STALL_TIME = 1.0  # s: standing still this long while the copilot holds the car is a stall
RETAKE_TIME = 1.0  # s: a takeover this soon after a hand-back is a re-take
STEER_STEP = 0.5  # executed steering may change by at most this per step (0.1 s), except in shield emergencies
ACTION_RESOLUTION = 1e-6  # actions are float32: a change of exactly STEER_STEP may read a few 1e-8 over it
ONSET_EVENTS = ("lapse", "swerve")  # the first word of the driver's events that can begin a failure
ONSET_WINDOW = 3.0  # s: an event that started longer than this before a failure is not its onset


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
        configuration.check_counts(self, "episodes", "max_steps", "workers")

    def to_dict(self) -> dict[str, Any]:
        return configuration.to_dict(self)


def failure_onset(failure: int, events: list[tuple[int, str]]) -> int | None:
    """The step at which the cause of a failure at step ``failure`` began: the last of the driver's ``events``
    (``(step, text)``, ``HumanDriver.events``) whose text starts with one of ``ONSET_EVENTS`` and which started at
    most ``ONSET_WINDOW`` before the failure; None when none did."""
    window = int(round(ONSET_WINDOW / CONTROL_PERIOD))
    starts = [t for t, text in events if text.split()[0] in ONSET_EVENTS and failure - window <= t <= failure]
    return max(starts, default=None)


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
    failure, takeovers, speeds, held, poses, steer = None, [], [], [], [], []
    alerted, alert_p, rho = [], [], 0.0
    start = time.perf_counter()
    for t in range(config.max_steps):
        action = human.act(obs, info)
        obs, _, term, trunc, info = env.step(action)
        steer.append(float(np.asarray(info.get("executed_action", action))[0]))
        speeds.append(float(info["speed"]))
        poses.append(env.unwrapped.car_state()[:3])
        assist = info.get("assist")
        held.append(assist is not None and assist["phase"] != "human")
        if assist is not None and assist["triggered"]:
            takeovers.append(t)
        if assist is not None:
            alert_p.append(assist.get("alert_probability"))
            rho += assist["rho"] if assist["phase"] != "human" else 0.0
            alerted.append(assist.get("alert") is not None)
        if failure is None and failed(info):
            failure = t
        if term or trunc or (stop_at_takeover and takeovers):
            break
    env.close()
    wall_s = round(time.perf_counter() - start, 2)
    steps = len(speeds)
    onset = None if failure is None else failure_onset(failure, list(getattr(human, "events", ())))
    after = after_takeover(np.array(speeds), np.array(held, dtype=bool), takeovers)
    alerts = alert_intervals(alerted)
    after["avoidable_stalls"] = sum(witness(REFERENCE, seed, poses[t], env_kwargs=config.env_kwargs)["witnessed"]
                                    for t in after.pop("stall_starts"))
    return {"driver": driver, "seed": int(seed), "assisted": models is not None, "steps": steps,
            "failure_step": failure, "onset_step": onset, "progress": float(info["progress"]),
            "answers_alerts": getattr(getattr(human, "config", None), "alert_reaction", None) is not None,
            "lap_complete": bool(info["lap_complete"]),
            "mean_speed": sum(speeds) / max(steps, 1), "takeovers": takeovers,
            "copilot_steps": int(sum(held)), "rho_steps": round(rho, 3), "alerts": alerts,
            "alert_probability": alert_p, **after,
            **steering_jumps(np.array(steer), np.array(held, dtype=bool), takeovers, alerts), "wall_s": wall_s}


def after_takeover(speeds: np.ndarray, held: np.ndarray, takeovers: list[int]) -> dict[str, Any]:
    """Stalls, hand-backs and re-takes of one drive (module docstring) from its per-step speed (world units/s), whether
    the copilot held the car at each step, and the steps of its takeovers.

    Returns ``stalls`` (runs of ``STALL_TIME`` or more below ``STALL_SPEED`` with the copilot holding the car),
    ``stall_steps`` (their steps in all), ``stall_starts`` (the first step of each), ``handbacks`` (the steps at
    which the human got the car back) and ``retakes`` (hand-backs followed by a takeover within ``RETAKE_TIME``).
    """
    still = (speeds < STALL_SPEED) & held
    edges = np.flatnonzero(np.diff(np.concatenate([[0], still.astype(np.int8), [0]])))
    runs = edges[1::2] - edges[::2]
    is_long = runs * CONTROL_PERIOD >= STALL_TIME - 1e-9
    long_runs = runs[is_long]
    handbacks = [int(t) for t in np.flatnonzero(held[:-1] & ~held[1:]) + 1]
    window = int(round(RETAKE_TIME / CONTROL_PERIOD))
    retakes = sum(any(h <= t <= h + window for t in takeovers) for h in handbacks)
    return {"stalls": int(len(long_runs)), "stall_steps": int(long_runs.sum()),
            "stall_starts": [int(t) for t in edges[::2][is_long]], "handbacks": handbacks, "retakes": int(retakes)}


def steering_jumps(steer: np.ndarray, held: np.ndarray, takeovers: list[int], alerts: list[list[int]],
                   ) -> dict[str, int]:
    """The steering jumps of one drive (module docstring) from its executed steering and whether the copilot held the
    car at each step, its takeover steps and its alert intervals.

    Returns ``steer_jumps`` (steps whose steering differs from the step before by more than ``STEER_STEP``, the
    copilot holding the car at one of the two) and ``steer_jumps_emergency`` (those from an emergency takeover to the
    hand-back that ends its hold).
    """
    n = len(steer)
    if n < 2:
        return {"steer_jumps": 0, "steer_jumps_emergency": 0}
    jumps = np.flatnonzero((np.abs(np.diff(steer)) > STEER_STEP + ACTION_RESOLUTION) & (held[1:] | held[:-1])) + 1
    emergency = np.zeros(n, dtype=bool)
    for t in takeovers:
        if not announced(t, alerts):
            back = np.flatnonzero(~held[t + 1:])
            emergency[t:(t + 2 + int(back[0])) if len(back) else n] = True
    return {"steer_jumps": int(len(jumps)), "steer_jumps_emergency": int(emergency[jumps].sum())}


def drive_job(job: tuple[str, int, DrivesConfig, bool, bool], models: tuple[Any, Any, Any]) -> dict[str, Any]:
    """A sweep's job: ``(driver, seed, config, assisted, stop_at_takeover)`` -> the drive's record."""
    driver, seed, config, assisted, stop = job
    return drive(driver, seed, config, models if assisted else None, stop_at_takeover=stop)


def run_drives(config: DrivesConfig, models: tuple[Any, Any, Any], options: SweepOptions | None = None,
               ) -> list[dict[str, Any]]:
    """Every drive of ``config`` alone and assisted; one record per (driver, seed), the two runs joined, with the
    ``REFERENCE`` driver's progress alone on the same seed (driven for it when it is not among the drivers).

    ``options``: how the sweep runs (default: ``config.workers`` processes, no store).
    """
    opts = options or SweepOptions.for_workers(config.workers)
    seeds = [config.seed + i for i in range(config.episodes)]
    jobs = [(("alone" if not a else "assisted", d, s), (d, s, config, a, False)) for d in config.drivers
            for s in seeds for a in (False, True)]
    if REFERENCE not in config.drivers:
        jobs += [(("alone", REFERENCE, s), (REFERENCE, s, config, False, False)) for s in seeds]
    runs = run_sweep(drive_job, jobs, models, opts, config=config, desc="drives")
    return [join_runs(runs[("alone", d, s)], runs[("assisted", d, s)], reference=runs[("alone", REFERENCE, s)])
            for d in config.drivers for s in seeds]


def join_runs(alone: dict[str, Any], assisted: dict[str, Any], *, reference: dict[str, Any] | None = None,
              ) -> dict[str, Any]:
    """One drive's record from its two runs: the outcome against the counterfactual (module docstring).

    ``reference``: the ``REFERENCE`` driver's run alone on the same seed (None: its progress is not recorded).
    """
    f_alone, f_assisted = alone["failure_step"], assisted["failure_step"]
    first = assisted["takeovers"][0] if assisted["takeovers"] else None
    lead = None
    if f_alone is not None and first is not None and first <= f_alone:
        lead = (f_alone - first) * CONTROL_PERIOD
    onset = alone.get("onset_step")  # None too for a run from a job store that lacks the field
    onset_s = None if f_alone is None or onset is None else (f_alone - onset) * CONTROL_PERIOD
    return {
        "driver": alone["driver"], "seed": alone["seed"], "steps": assisted["steps"],
        "needed": f_alone is not None, "failure_alone": f_alone, "failure_assisted": f_assisted,
        "prevented": f_alone is not None and f_assisted is None,
        "introduced": f_alone is None and f_assisted is not None,
        "takeovers": len(assisted["takeovers"]), "first_takeover": first, "lead_time_s": lead,
        "onset_before_failure_s": onset_s,
        "false_takeover": f_alone is None and first is not None,
        "copilot_share": assisted["copilot_steps"] / max(assisted["steps"], 1),
        "progress_alone": alone["progress"], "progress_assisted": assisted["progress"],
        "progress_reference": None if reference is None else reference["progress"],
        "speed_alone": alone["mean_speed"], "speed_assisted": assisted["mean_speed"],
        "stalls": assisted.get("stalls", 0), "stall_steps": assisted.get("stall_steps", 0),
        "avoidable_stalls": assisted.get("avoidable_stalls"),
        "handbacks": len(assisted.get("handbacks", ())), "retakes": assisted.get("retakes", 0),
        "steer_jumps": assisted.get("steer_jumps", 0),
        "steer_jumps_emergency": assisted.get("steer_jumps_emergency", 0),
        "wall_s_assisted": assisted["wall_s"], "answers_alerts": assisted.get("answers_alerts", False),
        **alert_fields(alone, assisted),
        "alert_probability": assisted.get("alert_probability", []),
    }


def summarise(records: list[dict[str, Any]]) -> dict[str, Any]:
    """The primary figures over ``records`` (one driver's or all)."""
    needed = [r for r in records if r["needed"]]
    fine = [r for r in records if not r["needed"]]
    leads = [r["lead_time_s"] for r in needed if r["lead_time_s"] is not None]
    onsets = [r["onset_before_failure_s"] for r in needed if r.get("onset_before_failure_s") is not None]
    in_time = [r for r in needed if r["lead_time_s"] is not None and r["lead_time_s"] >= LEAD_GOAL - 1e-9]
    ratio = [r["progress_assisted"] / r["progress_alone"] for r in fine if r["progress_alone"] > 0]
    against_ref = [r["progress_assisted"] / r["progress_reference"] for r in needed
                   if r.get("progress_reference")]
    taken = [r["takeovers"] for r in records if r["takeovers"]]
    return {
        "drives": len(records), "needed": len(needed),
        "prevented": sum(r["prevented"] for r in needed), "introduced": sum(r["introduced"] for r in fine),
        "false_takeovers": sum(r["false_takeover"] for r in fine), "fine": len(fine),
        "copilot_share_fine": _mean([r["copilot_share"] for r in fine]),
        "announced_in_time": len(in_time), "lead_median_s": float(np.median(leads)) if leads else None,
        "failures_with_onset": len(onsets), "onset_median_s": float(np.median(onsets)) if onsets else None,
        "progress_ratio_fine": _mean(ratio),
        "progress_needed_vs_reference": _mean(against_ref),
        "copilot_share_needed": _mean([r["copilot_share"] for r in needed]),
        "stalled_drives": sum(r.get("stalls", 0) > 0 for r in records),
        "stalls": sum(r.get("stalls", 0) for r in records),
        "avoidable_stalls": sum(r.get("avoidable_stalls") or 0 for r in records),
        "stall_s": CONTROL_PERIOD * sum(r.get("stall_steps", 0) for r in records),
        "taken_drives": len(taken), "takeovers_per_taken_drive": _mean(taken),
        "handbacks": sum(r.get("handbacks", 0) for r in records), "retakes": sum(r.get("retakes", 0) for r in records),
        "steer_jumps": sum(r.get("steer_jumps", 0) for r in records),
        "steer_jumps_emergency": sum(r.get("steer_jumps_emergency", 0) for r in records),
    }


def _mean(values: list[float]) -> float | None:
    return float(np.mean(values)) if values else None


def count_of(n: int, d: int) -> str:
    """A table cell ``n/d (p %)``; ``–`` when there is nothing to count (``d = 0``)."""
    return f"{n}/{d} ({100 * n / d:.0f} %)" if d else "–"


def _fmt(value: float | None, spec: str, scale: float = 1.0, unit: str = "") -> str:
    return "–" if value is None else f"{scale * value:{spec}}{unit}"


def _onset(summary: dict[str, Any]) -> str:
    """The failure-onset cell: the median onset and how many of the failures alone have one."""
    if not summary["needed"]:
        return "–"
    return f"{_fmt(summary['onset_median_s'], '.1f')} ({summary['failures_with_onset']}/{summary['needed']})"


def _groups(records: list[dict[str, Any]]) -> list[tuple[str, list[dict[str, Any]]]]:
    by_driver = [(d, [r for r in records if r["driver"] == d]) for d in dict.fromkeys(r["driver"] for r in records)]
    return [*by_driver, ("**all**", records)]


def _table(header: list[str], records: list[dict[str, Any]], cells: Any) -> str:
    """A per-driver table: a ``Driver`` column and ``header``, one row per driver and one for all, each row's cells
    ``cells(records of the group)``."""
    lines = ["| " + " | ".join(["Driver", *header]) + " |", "|" + "---|" * (len(header) + 1)]
    lines += ["| " + " | ".join([name, *cells(rs)]) + " |" for name, rs in _groups(records)]
    return "\n".join(lines)


def drives_table(records: list[dict[str, Any]]) -> str:
    """The primary table: every drive against the same driver alone on the same seed, per driver and in all.

    *Failure onset* is the median onset (module docstring) before the failures alone that have one, and in
    brackets how many of the failures alone have one.
    """
    def cells(rs: list[dict[str, Any]]) -> list[str]:
        s = summarise(rs)
        return [str(s["drives"]), str(s["needed"]), count_of(s["prevented"], s["needed"]),
                count_of(s["introduced"], s["drives"]), count_of(s["false_takeovers"], s["fine"]),
                _fmt(s["copilot_share_fine"], ".1f", 100, " %"), count_of(s["announced_in_time"], s["needed"]),
                _fmt(s["lead_median_s"], ".1f"), _onset(s), _fmt(s["progress_ratio_fine"], ".0f", 100, " %")]

    header = ["Drives", "Fail alone", "Prevented ↑", "Introduced ↓", "False takeovers ↓",
              "Copilot share, fine drives ↓", "Announced ≥ 0.5 s ↑", "Lead, median (s)",
              "Failure onset, median (s)", "Progress, fine drives ↑"]
    return _table(header, records, cells)


def after_takeover_table(records: list[dict[str, Any]]) -> str:
    """What happens after a takeover, per driver and in all: the progress of the drives that needed help against
    the expert's on the same seed, the copilot's share of them, stalls, takeovers, re-takes and steering jumps."""
    def cells(rs: list[dict[str, Any]]) -> list[str]:
        s = summarise(rs)
        return [str(s["needed"]), _fmt(s["progress_needed_vs_reference"], ".0f", 100, " %"),
                _fmt(s["copilot_share_needed"], ".1f", 100, " %"), count_of(s["stalled_drives"], s["drives"]),
                f"{s['stall_s']:.1f}", count_of(s["avoidable_stalls"], s["stalls"]),
                _fmt(s["takeovers_per_taken_drive"], ".1f"), str(s["handbacks"]),
                count_of(s["retakes"], s["handbacks"]),
                f"{s['steer_jumps'] - s['steer_jumps_emergency']} ({s['steer_jumps']})"]

    header = ["Needed help", f"Progress, needed drives, of the {REFERENCE}'s ↑", "Copilot share, needed drives ↓",
              "Drives with a stall ↓", "Stalled (s) ↓", f"Stalls the {REFERENCE} drives off from ↓",
              "Takeovers per drive taken over", "Hand-backs", f"Re-takes ≤ {RETAKE_TIME:g} s ↓",
              f"Steering jumps > {STEER_STEP:g} outside emergencies (all) ↓"]
    return _table(header, records, cells)


def alerts_table(records: list[dict[str, Any]]) -> str:
    """The alert's table (:mod:`~dsafe_agents.evaluation.alerts`), per driver and in all."""
    def cells(rs: list[dict[str, Any]]) -> list[str]:
        s = summarise_alerts(rs)
        return [count_of(s["false_alerts"], s["fine"]), count_of(s["early_alerts"], s["long_onsets"]),
                _fmt(s["alert_lead_median_s"], ".1f"), count_of(s["prevented_without_takeover"], s["needed"]),
                count_of(s["emergencies"], s["takeovers"]), _fmt(s["rho_share_fine"], ".1f", 100, " %")]

    header = ["Alerted, fine drives ↓", "Cause ≥ 1 s ahead: alerted ≥ 1 s ahead ↑", "Alert lead, median (s)",
              "Prevented with no takeover ↑", "Takeovers with no alert ↓", "ρ-weighted share, fine drives ↓"]
    return _table(header, records, cells)


def write_drives_report(out: Any, records: list[dict[str, Any]], config: DrivesConfig, wall_s: float) -> str:
    """Write ``drives.json``, ``drives.csv``, ``drives.md`` (the primary, after-takeover and alert tables) and
    ``alert_curve.md`` (:func:`~dsafe_agents.evaluation.alerts.alert_curve`) into ``out``; returns the three tables."""
    import csv
    import json
    from pathlib import Path

    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    table = (drives_table(records) + "\n\nAfter the takeover:\n\n" + after_takeover_table(records)
             + "\n\nAlerts:\n\n" + alerts_table(records))
    seeds = f"{config.seed}..{config.seed + config.episodes - 1}"
    header = (f"`dsafe benchmark` drives: {config.episodes} track seeds ({seeds}) per driver, {config.max_steps} "
              f"steps (10 Hz) each, every drive against the same driver alone; {wall_s / 60:.1f} min\n\n")
    alert = config.assist.alert
    curve = alert_curve_table(alert_curve(records, hold=alert.hold), level=alert.level)
    for name, text in (("drives.json", json.dumps(records, indent=1)), ("drives.md", header + table + "\n"),
                       ("alert_curve.md", header + curve + "\n")):
        tmp = out / f".{name}.tmp"
        tmp.write_text(text)
        tmp.replace(out / name)
    tmp = out / ".drives.csv.tmp"
    with open(tmp, "w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=sorted({k for r in records for k in r} - {"alert_probability"}),
                           extrasaction="ignore")  # the per-step probabilities stay in drives.json
        w.writeheader()
        w.writerows(records)
    tmp.replace(out / "drives.csv")
    return table
