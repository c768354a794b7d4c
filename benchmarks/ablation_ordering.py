"""Does an ablation run reproduce the paper's orderings? Paired differences against the default, from its records.

Every evaluator is measured on the same held-out tracks, so each variant's per-track minADE-K / minAOE-K is
compared with the default's on the same track: the mean difference, its standard error, and on how many
tracks the variant is worse. The evaluator's own error is also given against the recorded actions' rollout
through the same ``F_hat`` (``minADE_K_vs_recorded_rollout``), which leaves out the surrogate's error that every
variant shares. The copilots are compared by their executed plans' unsafe rate (collision or off-road), at
calm and at risky instants.

Usage: ``python benchmarks/ablation_ordering.py runs/ablate_full``
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np

from dsafe_agents.evaluation.ablation import unsafe_by_instant

EVALUATORS = ("no_position", "no_action", "no_vision", "obs15", "obs25", "pred25", "pred35")
COPILOTS = ("no_position", "no_vision", "obs5", "obs15", "pred10", "pred20")


def _load(records: Path, name: str) -> dict | None:
    path = records / f"{name}.json"
    return json.loads(path.read_text()) if path.is_file() else None


def paired(variant: list[float], default: list[float]) -> tuple[float, float, int, int]:
    """Mean and standard error of ``variant - default`` over tracks, tracks where the variant is worse, tracks."""
    d = np.asarray(variant) - np.asarray(default)
    se = float(d.std(ddof=1) / np.sqrt(len(d))) if len(d) > 1 else float("nan")
    return float(d.mean()), se, int((d > 0).sum()), len(d)


def evaluator_rows(records: Path, backbones: tuple[str, ...]) -> list[str]:
    base = _load(records, "evaluator_diffusion_default")
    if base is None:
        return []
    rows = ["| evaluator | minADE-K | Δ minADE-K vs default (± s.e.) | worse on tracks | minAOE-K | Δ minAOE-K "
            "(± s.e.) | minADE-K vs recorded rollout |", "|---|---|---|---|---|---|---|"]
    names = [f"diffusion_{v}" for v in EVALUATORS] + [f"{b}_default" for b in backbones]
    rows.append(f"| diffusion_default | {base['minADE_K']:.2f} | – | – | {base['minAOE_K']:.3f} | – | "
                f"{base['minADE_K_vs_recorded_rollout']:.2f} |")
    for name in names:
        r = _load(records, f"evaluator_{name}")
        if r is None:
            continue
        m, se, worse, n = paired(r["minADE_K_per_track"], base["minADE_K_per_track"])
        ma, sea, _, _ = paired(r["minAOE_K_per_track"], base["minAOE_K_per_track"])
        rows.append(f"| {name} | {r['minADE_K']:.2f} | {m:+.2f} ± {se:.2f} | {worse}/{n} | {r['minAOE_K']:.3f} | "
                    f"{ma:+.3f} ± {sea:.3f} | {r['minADE_K_vs_recorded_rollout']:.2f} |")
    floor = base["recorded_actions_ADE"]
    rows.append(f"\nSurrogate floor (the recorded actions through F_hat, 20/30): minADE {floor:.2f}, minAOE "
                f"{base['recorded_actions_AOE']:.3f}; holding the last action: {base['hold_last_action_ADE']:.2f}.")
    return rows


def copilot_rows(records: Path, backbones: tuple[str, ...]) -> list[str]:
    rows = ["| copilot | F1 | unsafe, calm instants | unsafe, risky instants | TP/FP/FN/TN |", "|---|---|---|---|---|"]
    names = ["diffusion_default_guided", "diffusion_default"] + [f"diffusion_{v}_guided" for v in COPILOTS] + \
        [f"{b}_default" for b in backbones]
    for name in names:
        r = _load(records, f"copilot_{name}")
        if r is None:
            continue
        counts = unsafe_by_instant(r)
        (cb, cn), (rb, rn) = counts["calm"], counts["risky"]
        rows.append(f"| {name} | {r['f1']:.2f} | {cb}/{cn} ({cb / max(cn, 1):.2f}) | {rb}/{rn} ({rb / max(rn, 1):.2f}) "
                    f"| {r['tp']}/{r['fp']}/{r['fn']}/{r['tn']} |")
    return rows


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("run", type=Path, help="the --out folder of a `dsafe ablate` run")
    parser.add_argument("--baselines", default="lstm_gmm,bet", help="comma-separated baseline backbones")
    args = parser.parse_args()
    records = args.run / "records"
    if not records.is_dir():
        parser.error(f"{records} is not a folder: give the --out folder of a `dsafe ablate` run")
    backbones = tuple(b for b in args.baselines.split(",") if b)
    print("\n".join(evaluator_rows(records, backbones)))
    print()
    print("\n".join(copilot_rows(records, backbones)))


if __name__ == "__main__":
    main()
