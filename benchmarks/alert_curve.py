"""The alert's lead against its false alerts as the alert level varies, replayed from a finished drives benchmark.

Reads the run's ``drives.json`` (``dsafe benchmark --out RUN``, which also writes ``alert_curve.md``, and
``alert_curve.png`` unless ``--no-figures``). Every assisted drive records the alert's failure probability at each
step; until its first takeover the drive is the drive alone, so the first step at which the probability reaches a
level is where that level's alert would have come (``dsafe_agents/evaluation/alerts.py``; the drivers that answer
alerts are left out). Prints the curve, with ``--hold`` replans in a row, writes ``alert_curve.png`` into the
run folder (or ``--png``), and, with ``--budget``, the lowest level whose alert raises on at most that share of
the fine drives (the calibration of ``alert.level`` on validation drives). The alert figures of
``docs/results.md`` come from this.

Usage: ``python benchmarks/alert_curve.py runs/drives [--hold 2] [--level 0.7] [--budget 0.1]``
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

from dsafe_agents.alert import AlertConfig
from dsafe_agents.evaluation.alerts import alert_curve, alert_curve_table, calibrated_level
from dsafe_agents.evaluation.plots import plot_alert_curve


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("run", type=Path, help="a `dsafe benchmark --out` folder (or its drives.json)")
    p.add_argument("--hold", type=int, default=None, help="replans in a row at or above the level (default: shipped)")
    p.add_argument("--level", type=float, default=None, help="the level to mark (default: the shipped alert.level)")
    p.add_argument("--budget", type=float, default=None, help="print the lowest level within this false-alert share")
    p.add_argument("--png", type=Path, default=None, help="where to write the figure (default RUN/alert_curve.png)")
    a = p.parse_args()
    path = a.run / "drives.json" if a.run.is_dir() else a.run
    if not path.is_file():
        p.error(f"no drives.json at {path}: give a `dsafe benchmark --out` folder of a run with drives")
    if a.hold is not None and a.hold < 1:
        p.error(f"--hold must be at least 1, got {a.hold}")
    records = json.loads(path.read_text())
    if not any(r.get("alert_probability") for r in records):
        p.error(f"{path} records no alert probabilities (a run with alert.enabled=false, or an older run)")
    level = AlertConfig().level if a.level is None else a.level
    hold = AlertConfig().hold if a.hold is None else a.hold
    points = alert_curve(records, hold=hold)
    print(alert_curve_table(points, level=level))
    png = plot_alert_curve(points, level=level, path=a.png or path.parent / "alert_curve.png")
    print(f"\nwrote {png}")
    if a.budget is not None:
        chosen = calibrated_level(records, false_alert_budget=a.budget, hold=hold)
        print(f"lowest level alerting at most {a.budget:.0%} of the fine drives, hold {hold}: {chosen}")


if __name__ == "__main__":
    main()
