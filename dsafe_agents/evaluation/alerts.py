"""The alert judged on whole drives (:mod:`dsafe_agents.alert`): false alerts, lead and what the warning alone does.

Per drive (:func:`alert_fields`, part of every drives-benchmark record):

* a *false alert*: an alert on a drive whose driver alone never fails;
* the *alert lead*: seconds from the first alert to the failure the driver alone makes (None when no alert came
  before it). A failure whose cause began ``EARLY`` or more before it (the failure onset of
  :mod:`~dsafe_agents.evaluation.drives`) counts as *alerted early* when its alert lead is ``EARLY`` or more;
* an *emergency*: a takeover that no alert announced in the ``EMERGENCY_WINDOW`` before it (the shield acting
  without warning);
* *prevented with no takeover*: a failure alone that the assisted drive avoids while the copilot never takes the
  car (the warning alone did it, for drivers that answer alerts, ``HumanConfig.alert_reaction``);
* the *ρ-weighted share*: the mean ρ over the drive's steps (0 while the human drives alone).

:func:`alert_curve` replays the recorded failure probabilities at other alert levels: until the first takeover an
assisted drive is the drive alone, so the first step at which the probability reaches a level is where that level's
alert would have come. It holds for drivers whose driving does not depend on the alert.
"""

from __future__ import annotations

from typing import Any

import numpy as np

from dsafe_agents.alert import AlertConfig, AlertMonitor
from dsafe_env.kinematics import CONTROL_PERIOD

EARLY = 1.0  # s: the lead an alert needs to count as early, and the onset a failure needs to be announceable so
EMERGENCY_WINDOW = 3.0  # s: a takeover with no alert this long before it is an emergency
CURVE_LEVELS = tuple(float(v) for v in np.round(np.linspace(0.2, 1.0, 17), 3))  # the levels of the alert curve


def alert_intervals(active: list[bool]) -> list[list[int]]:
    """``[start, end)`` step intervals over which an alert was raised, from per-step flags."""
    edges = np.flatnonzero(np.diff(np.concatenate([[0], np.asarray(active, dtype=np.int8), [0]])))
    return [[int(a), int(b)] for a, b in zip(edges[::2], edges[1::2], strict=True)]


def announced(takeover: int, intervals: list[list[int]]) -> bool:
    """Whether an alert (``intervals``, ``[first, last]`` steps) was up within ``EMERGENCY_WINDOW`` before the
    takeover step: a takeover that was not is a shield emergency."""
    window = int(round(EMERGENCY_WINDOW / CONTROL_PERIOD))
    return any(start <= takeover and end >= takeover - window for start, end in intervals)


def alert_fields(alone: dict[str, Any], assisted: dict[str, Any]) -> dict[str, Any]:
    """The alert's figures of one drive (module docstring) from its two runs' records."""
    f_alone = alone["failure_step"]
    intervals = assisted.get("alerts", [])
    starts = [s for s, _ in intervals if f_alone is None or s <= f_alone]
    lead = None if f_alone is None or not starts else (f_alone - starts[0]) * CONTROL_PERIOD
    takeovers = assisted["takeovers"]
    return {
        "alerted": bool(intervals), "alert_lead_s": lead,
        "false_alert": f_alone is None and bool(intervals),
        "emergencies": sum(not announced(t, intervals) for t in takeovers),
        "prevented_without_takeover": f_alone is not None and assisted["failure_step"] is None and not takeovers,
        "rho_share": assisted.get("rho_steps", 0.0) / max(assisted["steps"], 1),
    }


def early_alerts(needed: list[dict[str, Any]]) -> tuple[int, int]:
    """Of the failures alone whose cause began ``EARLY`` or more before them, how many were alerted ``EARLY`` ahead:
    ``(alerted early, such failures)``."""
    long = [r for r in needed if (r.get("onset_before_failure_s") or 0.0) >= EARLY - 1e-9]
    return sum((r.get("alert_lead_s") or 0.0) >= EARLY - 1e-9 for r in long), len(long)


def summarise_alerts(records: list[dict[str, Any]]) -> dict[str, Any]:
    """The alert's figures over ``records`` (one driver's or all)."""
    needed = [r for r in records if r["needed"]]
    fine = [r for r in records if not r["needed"]]
    leads = [r["alert_lead_s"] for r in needed if r.get("alert_lead_s") is not None]
    early, long = early_alerts(needed)
    return {
        "fine": len(fine), "needed": len(needed), "false_alerts": sum(r.get("false_alert", False) for r in fine),
        "early_alerts": early, "long_onsets": long, "alert_lead_median_s": float(np.median(leads)) if leads else None,
        "prevented_without_takeover": sum(r.get("prevented_without_takeover", False) for r in needed),
        "takeovers": sum(r.get("takeovers", 0) for r in records),
        "emergencies": sum(r.get("emergencies", 0) for r in records),
        "rho_share_fine": float(np.mean([r.get("rho_share", 0.0) for r in fine])) if fine else None,
    }


def first_reaching(probabilities: list[float | None], level: float, hold: int, until: int | None) -> int | None:
    """The first step at which ``probabilities`` (per step, None: not computed) raise the alert at ``level`` with
    ``hold`` (:class:`~dsafe_agents.alert.AlertMonitor`), before step ``until`` (None: the whole drive); None when
    they never do."""
    monitor = AlertMonitor(AlertConfig(level=level, hold=hold))
    return next((t for t, p in enumerate(probabilities[:until]) if monitor.count(p)), None)


def _first_alert(record: dict[str, Any], level: float, hold: int) -> int | None:
    """The step of a drive's first alert at ``level``, from its recorded probabilities up to its first takeover
    (and, on a drive that fails alone, up to that failure)."""
    ends = [t for t in (record["first_takeover"], record["failure_alone"]) if t is not None]
    return first_reaching(record.get("alert_probability", []), level, hold, min(ends) + 1 if ends else None)


def alert_curve(records: list[dict[str, Any]], *, levels: tuple[float, ...] = CURVE_LEVELS, hold: int = 1,
                ) -> list[dict[str, Any]]:
    """Lead against false alerts as the alert level varies (module docstring): per level the share of fine drives
    alerted (``false_alerts``), the share of the failures whose cause began ``EARLY`` or more before them alerted
    ``EARLY`` ahead (``early_alerts``), the share of all failures alerted at all and their median lead.

    ``records`` need ``alert_probability`` (drives-benchmark records); drives of drivers that answer alerts are left
    out (their drives depend on the alert).
    """
    records = [r for r in records if not r.get("answers_alerts")]
    points = []
    for level in levels:
        replayed = []
        for r in records:
            t = _first_alert(r, float(level), hold)
            lead = None if t is None or not r["needed"] else (r["failure_alone"] - t) * CONTROL_PERIOD
            replayed.append({**r, "alert_lead_s": lead, "false_alert": not r["needed"] and t is not None})
        s = summarise_alerts(replayed)
        alerted = sum(r["alert_lead_s"] is not None for r in replayed)
        points.append({"level": float(level), "false_alerts": s["false_alerts"] / max(s["fine"], 1),
                       "early_alerts": s["early_alerts"] / max(s["long_onsets"], 1),
                       "alerted": alerted / max(s["needed"], 1), "lead_median_s": s["alert_lead_median_s"]})
    return points


def alert_curve_table(points: list[dict[str, Any]], *, level: float) -> str:
    """:func:`alert_curve`'s points as a table, the row of the configured ``level`` in bold."""
    lines = [f"| Alert level | Alerted, fine drives ↓ | Cause ≥ {EARLY:g} s ahead: alerted ≥ {EARLY:g} s ahead ↑ | "
             "Failures alerted | Alert lead, median (s) |", "|---|---|---|---|---|"]
    for p in points:
        lead = "–" if p["lead_median_s"] is None else f"{p['lead_median_s']:.1f}"
        mark = "**" if abs(p["level"] - level) < 1e-9 else ""
        lines.append(f"| {mark}{p['level']:.2f}{mark} | {100 * p['false_alerts']:.0f} % | "
                     f"{100 * p['early_alerts']:.0f} % | {100 * p['alerted']:.0f} % | {lead} |")
    return "\n".join(lines)


def calibrated_level(records: list[dict[str, Any]], *, false_alert_budget: float, hold: int = 1) -> float | None:
    """The lowest level of ``CURVE_LEVELS`` whose alert, with ``hold``, raises on at most ``false_alert_budget`` of
    the fine drives of ``records`` (validation drives; the alert's calibration); None when no level does."""
    fits = [p["level"] for p in alert_curve(records, hold=hold) if p["false_alerts"] <= false_alert_budget + 1e-9]
    return min(fits, default=None)
