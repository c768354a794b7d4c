"""Table III of a finished ``dsafe benchmark`` run with three decimals, paired differences and failures.

Reads the run's ``records.json``. Prints the table with jerk and fidelity to three decimals, then one method
(default ``diffusion_safe``) minus each other method, paired by (human, seed) over the handovers both
triggered: mean ± standard error, and in how many handovers it is lower (jerk) or higher (fidelity), also over
the paper's window as written where the records have it. Last, every failed handover: method, human, seed,
failure, trigger step and the step at which the human alone fails. Then, for the compared method, when the
trigger handed over: first triggers in the first 1.5 s of an episode, leads under 0.5 s / 1 s before the
unassisted failure, and the mean over handovers of the lowest certificate of the plans kept in the window. The
paired and trigger-timing figures of ``docs/results.md`` come from this.

Usage: ``python benchmarks/handover_paired.py runs/v3/handover [--method diffusion_safe]``
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

from dsafe_agents.controller import HANDOVER_METHODS
from dsafe_agents.evaluation.benchmark import paired_difference, paper_window_table, table_iii
from dsafe_env.kinematics import CONTROL_PERIOD


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("run", type=Path, help="a `dsafe benchmark --out` folder (or its records.json)")
    p.add_argument("--method", default="diffusion_safe", help="the method the others are compared with")
    a = p.parse_args()
    path = a.run / "records.json" if a.run.is_dir() else a.run
    try:
        records = json.loads(path.read_text())
    except (OSError, ValueError) as e:
        p.error(f"{path}: no readable records.json ({e})")
    methods = [m for m in HANDOVER_METHODS if any(r["method"] == m for r in records)]
    if a.method not in methods:
        p.error(f"--method {a.method!r} is not in {path} (it has {methods})")
    print(f"records: {path}, compared method: {a.method}\n")
    print(table_iii(records, tuple(methods), decimals=3))
    paper_window = all("paper_window_jerk" in r for r in records if r["triggered"])  # not every records file has it
    if paper_window:
        print("\n" + paper_window_table(records, tuple(methods)))
    print()
    for other in (m for m in methods if m != a.method):
        try:
            j = paired_difference(records, a.method, other, "jerk")
            f = paired_difference(records, a.method, other, "fidelity")
        except ValueError as e:
            print(f"{a.method} - {other}: {e}")
            continue
        print(f"{a.method} - {other}: jerk {j['mean']:+.3f} ± {j['sem']:.3f} (lower in {j['lower']} of {j['n']}), "
              f"fidelity {f['mean']:+.3f} ± {f['sem']:.3f} (higher in {f['higher']} of {f['n']})")
        if paper_window:
            j = paired_difference(records, a.method, other, "paper_window_jerk")
            f = paired_difference(records, a.method, other, "paper_window_fidelity")
            print(f"  over the paper's window as written: jerk {j['mean']:+.3f} ± {j['sem']:.3f} (lower in "
                  f"{j['lower']} of {j['n']}), fidelity {f['mean']:+.3f} ± {f['sem']:.3f} (higher in {f['higher']})")
    print("\nfailed handovers (method, human, seed, failure, trigger step, unassisted failure step):")
    for r in records:
        if r["triggered"] and not r["success"]:
            print(f"  {r['method']} {r['human']} {r['seed']} {r['failure']} {r['trigger_step']} "
                  f"{r['unassisted_failure_step']}")
    trig = [r for r in records if r["method"] == a.method and r["triggered"]]
    leads = [r["lead_time_s"] for r in trig if r.get("lead_time_s") is not None]
    certs = [r["min_plan_certificate"] for r in trig if r.get("min_plan_certificate") is not None]
    early = [r for r in trig if r["trigger_step"] * CONTROL_PERIOD <= 1.5 + 1e-9]
    print(f"\ntrigger timing ({a.method}, {len(trig)} handovers): first trigger in the first 1.5 s in {len(early)} "
          f"({sum(r['human'] == 'aggressive' for r in early)} aggressive); lead under 0.5 s in "
          f"{sum(x < 0.5 for x in leads)} and under 1 s in {sum(x < 1.0 for x in leads)} of {len(leads)} "
          f"announced failures; lowest kept-plan certificate over the window, mean "
          + (f"{sum(certs) / len(certs):.2f}" if certs else "–"))


if __name__ == "__main__":
    main()
