"""The metrics of one trained evaluator or copilot checkpoint on a store, written as a report (``dsafe eval``).

:func:`evaluate_component` loads the checkpoint (diffusion or a baseline), computes the role's metrics of
:mod:`dsafe_agents.evaluation.component_metrics` (evaluator: minADE-K / minAOE-K; copilot: surrogate
collision / off-road rates, optionally the simulator F1 trials) and, with ``out``, writes
``eval_<role>.json`` and ``<role>_samples.png`` (sampled plans against the recorded future).
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from dsafe_agents.evaluation.component_metrics import DEFAULT_LATENT_CACHE

SAMPLES = {"evaluator": 15, "copilot": 10}  # K per window of each role (Sec. IV-A)


@dataclass(frozen=True, kw_only=True)
class ComponentEvalJob:
    """Settings of one component evaluation.

    Attributes:
        role: ``"evaluator"`` or ``"copilot"``.
        checkpoint: the ``<role>.pt`` to evaluate.
        data: demonstration store with the test episodes.
        episodes: ``"val"`` (the checkpoint's held-out episodes of this store), ``"all"``, or indices ``"0,3,7"``.
        samples: plans per window, K (None: the role's, :data:`SAMPLES`).
        windows: test windows, evenly spaced over the episodes.
        batch: windows sampled together.
        dynamics: fitted surrogate JSON (None: ``BicycleModel.default()``).
        seed: sampling seed.
        latent_cache: folder of the stores' precomputed latents.
        out: folder of the report (None: metrics only).
        f1_tracks / f1_trials / f1_data / guided: copilot F1 trials on this many tracks (0: none) of ``f1_data``
            (None: ``data``), trials per track, with safety-guided plans (diffusion).
        progress: show progress bars.
    """

    role: str
    checkpoint: Path
    data: Path
    episodes: str = "val"
    samples: int | None = None
    windows: int = 200
    batch: int = 16
    dynamics: Path | None = None
    seed: int = 0
    latent_cache: Path = DEFAULT_LATENT_CACHE
    out: Path | None = None
    f1_tracks: int = 0
    f1_trials: int = 10
    f1_data: Path | None = None
    guided: bool = False
    progress: bool = True

    def __post_init__(self) -> None:
        if self.role not in SAMPLES:
            raise ValueError(f"role must be one of {sorted(SAMPLES)}, got {self.role!r}")
        if self.samples is None:
            object.__setattr__(self, "samples", SAMPLES[self.role])
        for name, low in (("samples", 1), ("windows", 1), ("batch", 1), ("f1_tracks", 0), ("f1_trials", 1)):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, int) or v < low:
                raise ValueError(f"{name} must be an integer >= {low}, got {v!r}")


def _metrics_of(job: ComponentEvalJob, policy: Any, dynamics: Any) -> dict[str, Any]:
    from dsafe_agents.data.store import open_store
    from dsafe_agents.evaluation import component_metrics as cm

    fn = {"evaluator": cm.evaluator_metrics, "copilot": cm.copilot_metrics}[job.role]
    m = fn(policy, job.data, open_store(job.data), windows=job.windows, samples=job.samples, episodes=job.episodes,
           batch=job.batch, seed=job.seed, latent_cache=job.latent_cache, dynamics=dynamics,
           progress=job.progress, rollouts=job.out is not None)
    if job.role == "copilot" and job.f1_tracks > 0:
        f1_data = job.f1_data or job.data
        t = cm.copilot_trials(policy, f1_data, open_store(f1_data), tracks=job.f1_tracks, trials=job.f1_trials,
                              guided=job.guided, seed=job.seed, latent_cache=job.latent_cache, dynamics=dynamics,
                              progress=job.progress)
        m["f1_trials"] = {k: v for k, v in t.items() if k != "per_trial"}
    return m


def evaluate_component(job: ComponentEvalJob) -> dict[str, Any]:
    """The metrics of ``job`` (with ``checkpoint`` and ``data``); with ``job.out``, also the report files.

    Raises:
        ValueError: a checkpoint of another role, a store without test windows, guidance for a baseline, ...
        FileNotFoundError: a missing checkpoint, store or surrogate file.
    """
    from dsafe_agents.evaluation.plots import plot_sampled_plans
    from dsafe_agents.loading import load_policy
    from dsafe_agents.surrogate import BicycleModel

    policy = load_policy(job.checkpoint, job.role)  # a baseline checkpoint is a drop-in replacement
    dyn = BicycleModel.load(job.dynamics) if job.dynamics else BicycleModel.default()
    m = _metrics_of(job, policy, dyn)
    positions = m.pop("positions", None)
    m.update(checkpoint=str(job.checkpoint), data=str(job.data))
    if job.out is not None:
        job.out.mkdir(parents=True, exist_ok=True)
        path = job.out / f"eval_{job.role}.json"
        tmp = path.with_name(f".{path.name}.tmp")
        tmp.write_text(json.dumps(m, indent=2))
        tmp.replace(path)
        plot_sampled_plans(positions["plans_xy"], positions["future_xy"], positions["state"],
                           job.out / f"{job.role}_samples.png",
                           f"{job.role}: {job.samples} sampled plans (through the surrogate) vs the recorded "
                           "future, car frame (world units)")
    return m
