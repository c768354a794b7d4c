"""Identify the kinematic bicycle surrogate F_hat from demonstration stores (Sec. II-F): fit, report, save.

:func:`fit_surrogate_job` fits the parameters on the training episodes of the stores and reports the
position and heading errors after 1.5 s and 3 s on the held-out episodes, for the fitted and the unfitted
default parameters; the report is saved with the parameters (``BicycleModel.save``). ``dsafe
fit-dynamics`` is its command line.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from dsafe_agents.surrogate import BicycleModel, FitConfig

REPORT_HORIZONS = ((15, "1.5s"), (30, "3.0s"))  # (steps at 10 Hz, label) of the held-out error report


@dataclass(frozen=True, kw_only=True)
class SurrogateJob:
    """Settings of one identification of F_hat.

    Attributes:
        data: demonstration stores (their rollouts are joined).
        out: the JSON file of the fitted parameters and the report.
        fit: the fit (rollout horizon of the loss, Adam steps, ..., seed of the split, the windows and torch).
        val_fraction: fraction of episodes held out for the report, in (0, 1).
        progress: show a progress bar.
    """

    data: tuple[Path, ...]
    out: Path
    fit: FitConfig = field(default_factory=FitConfig)
    val_fraction: float = 0.2
    progress: bool = True

    def __post_init__(self) -> None:
        object.__setattr__(self, "data", tuple(Path(p) for p in self.data))
        object.__setattr__(self, "out", Path(self.out))
        if not self.data:
            raise ValueError("at least one store is needed")
        if not 0 < self.val_fraction < 1:
            raise ValueError(f"val_fraction must be in (0, 1), got {self.val_fraction!r}")


def held_out_errors(models: dict[str, BicycleModel], states: np.ndarray, actions: np.ndarray,
                    ends: np.ndarray) -> dict[str, float]:
    """``<name>_pos_err_<h>_mean`` / ``_median`` (world units) and ``<name>_heading_err_<h>_mean`` (rad) of each
    model's open-loop rollouts of the recorded actions, at the end of each :data:`REPORT_HORIZONS` horizon."""
    from dsafe_agents.surrogate import pose_errors, window_starts

    report: dict[str, float] = {}
    for name, m in models.items():
        for horizon, label in REPORT_HORIZONS:
            pos, head = pose_errors(m, states, actions, window_starts(ends, horizon), horizon)
            report[f"{name}_pos_err_{label}_mean"] = round(float(pos[:, -1].mean()), 3)
            report[f"{name}_pos_err_{label}_median"] = round(float(np.median(pos[:, -1])), 3)
            report[f"{name}_heading_err_{label}_mean"] = round(float(head[:, -1].mean()), 4)
    return report


def fit_surrogate_job(job: SurrogateJob) -> tuple[BicycleModel, dict[str, Any]]:
    """Fit F_hat on the training episodes of ``job.data``, write ``job.out``; returns the model and its report.

    Raises:
        ValueError: a store that cannot be read as a demonstration store.
    """
    import torch

    from dsafe_agents.data.transitions import load_rollouts, split_rollouts
    from dsafe_agents.surrogate import fit_bicycle

    torch.manual_seed(job.fit.seed)
    states, actions, ends = load_rollouts(job.data)
    (s_tr, a_tr, e_tr), (s_va, a_va, e_va) = split_rollouts(states, actions, ends, job.val_fraction, job.fit.seed)
    print(f"config: {job.fit}")
    print(f"data: {len(states)} steps in {len(ends)} episodes ({len(e_tr)} train, {len(e_va)} held out)")
    t0 = time.perf_counter()
    model = fit_bicycle(s_tr, a_tr, e_tr, job.fit, progress=job.progress)
    wall = time.perf_counter() - t0
    report: dict[str, Any] = {"steps": int(len(states)), "episodes": int(len(ends)), "fit_seconds": round(wall, 2)}
    report.update(held_out_errors({"default": BicycleModel(), "fitted": model}, s_va, a_va, e_va))
    model.save(job.out, report=report)
    return model, report
