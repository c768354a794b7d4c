"""The component ablations and baseline comparisons (Tables I, II, IV, V; Sec. IV-B, IV-C).

:func:`run_ablation` trains, with one :class:`AblationBudget` for every variant: the visual encoder; the
evaluator variants of Table I (:data:`EVALUATOR_VARIANTS`) on the human store; the copilot variants of
Table II (:data:`COPILOT_VARIANTS`) on the expert store; and LSTM-GMM and BET in both roles (Tables IV,
V), all as :mod:`dsafe_agents.training.jobs` (the same data, horizons, split, optimiser and seed). Then it
measures each with :mod:`dsafe_agents.evaluation.component_metrics` (evaluators: minADE-K / minAOE-K on the
held-out episodes of the human store; copilots: F1 / collision / off-road by simulator execution on
``tracks`` tracks of the human store × ``trials``) and writes into ``out``: one JSON record per variant
under ``records/``, ``tables.md`` (the four Markdown tables) and ``ablate.json`` (config, budget, wall
times). Finished stages (checkpoints, records) are reused when it runs again. ``dsafe ablate`` is its
command line.
"""

from __future__ import annotations

import json
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from dsafe_agents.guidance import GuidanceConfig


@dataclass(frozen=True)
class AblationBudget:
    """Training and evaluation budget shared by every variant.

    Attributes:
        encoder_steps / encoder_images: autoencoder optimiser steps and training images.
        steps: optimiser steps of every evaluator / copilot (diffusion or baseline).
        batch_size: windows per step.
        lr: peak learning rate (AdamW, cosine with warm-up).
        channels: U-Net channels of the diffusion policies.
        eval_windows: held-out evaluator windows for minADE / minAOE.
        samples: K of minADE-K / minAOE-K.
        tracks / trials: copilot trials (Sec. IV-A: 20 tracks × 10 trials).
        val_fraction: held-out episodes of each store.
    """

    encoder_steps: int
    encoder_images: int
    steps: int
    batch_size: int
    lr: float
    channels: tuple[int, ...]
    eval_windows: int
    samples: int
    tracks: int
    trials: int
    val_fraction: float

    def __post_init__(self) -> None:
        for name in ("encoder_steps", "encoder_images", "steps", "batch_size", "eval_windows", "samples", "tracks",
                     "trials"):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, int) or v < 1:
                raise ValueError(f"budget {name} must be an integer >= 1, got {v!r}")
        if not self.lr > 0:
            raise ValueError(f"budget lr must be > 0, got {self.lr!r}")
        if not 0 < self.val_fraction < 1:
            raise ValueError(f"budget val_fraction must be in (0, 1), got {self.val_fraction!r}")


BUDGETS = {
    # sized to finish on 2 shared CPU cores well under an hour
    "quick": AblationBudget(encoder_steps=400, encoder_images=4000, steps=600, batch_size=128, lr=3e-3,
                            channels=(16, 32), eval_windows=120, samples=15, tracks=20, trials=5, val_fraction=0.2),
    "full": AblationBudget(encoder_steps=1500, encoder_images=20000, steps=3000, batch_size=256, lr=3e-3,
                           channels=(32, 64), eval_windows=200, samples=15, tracks=20, trials=10, val_fraction=0.2),
}
# budget fields a run may override one by one (the command's flags), with what they are
OVERRIDES = {"steps": "optimiser steps", "batch_size": "batch size", "encoder_steps": "encoder steps",
             "encoder_images": "encoder images", "eval_windows": "evaluator test windows",
             "tracks": "copilot tracks", "trials": "trials per track"}
TRAIN_STEPS_FLAG = "--train-steps"  # the command's flag of the override "steps" (optimiser steps)


def override_flag(name: str) -> str:
    """The ``dsafe ablate`` flag of the budget field ``name`` of :data:`OVERRIDES`."""
    return TRAIN_STEPS_FLAG if name == "steps" else f"--{name.replace('_', '-')}"


ENCODER_MAX_BATCH = 32  # the encoder trains on at most this many images per step
# The guided copilot rows use the paper's guidance (Eq. 12 alone). The shipped pace and smoothness terms are
# for the closed loop, which replans every step: held open-loop for the whole plan, the pace term's speed
# makes the default copilot's plans unsafe at 58 % of the calm instants (5 % with Eq. 12 alone).
TRIAL_GUIDANCE = GuidanceConfig.paper()


@dataclass(frozen=True)
class Variant:
    """One row of Table I or II: a name, its label, the switches it changes and its horizons."""

    name: str
    label: str
    switches: dict[str, Any]
    t_obs: int
    t_pred: int


EVALUATOR_VARIANTS = (
    Variant("default", "Ours (Dflt.)", {}, 20, 30),
    Variant("no_position", "w/o position", {"use_position": False}, 20, 30),
    Variant("no_action", "w/o action", {"use_action_history": False}, 20, 30),
    Variant("no_vision", "w/o vis.", {"use_vision": False}, 20, 30),
    Variant("flat_window", "flat window", {"obs_step_dim": 0}, 20, 30),
    Variant("obs15", "Abl. Obs 1", {}, 15, 30),
    Variant("obs25", "Abl. Obs 2", {}, 25, 30),
    Variant("pred25", "Abl. Pred 1", {}, 20, 25),
    Variant("pred35", "Abl. Pred 2", {}, 20, 35),
)
COPILOT_VARIANTS = (
    Variant("default", "Ours (Dflt.)", {}, 10, 15),
    Variant("no_position", "w/o position", {"use_position": False}, 10, 15),
    Variant("no_vision", "w/o vis.", {"use_vision": False}, 10, 15),
    Variant("obs5", "Abl. Obs 1", {}, 5, 15),
    Variant("obs15", "Abl. Obs 2", {}, 15, 15),
    Variant("pred10", "Abl. Pred 1", {}, 10, 10),
    Variant("pred20", "Abl. Pred 2", {}, 10, 20),
)
BASELINE_ROWS = (("lstm_gmm", "LSTM-GMM"), ("bet", "BET"))
TABLES = ("1", "2", "4", "5")


@dataclass(frozen=True, kw_only=True)
class AblationConfig:
    """Settings of one ablation run.

    Attributes:
        out: run folder (checkpoints, records, tables.md, ablate.json); reused when it exists.
        budget: name of the budget preset in :data:`BUDGETS`.
        overrides: budget fields of :data:`OVERRIDES` replaced in the preset (e.g. ``{"steps": 3000}``).
        eval_data / copilot_data: the human store (evaluators, copilot trials) and the expert store (copilots).
        test_data: a store of drives no model trains on whose every episode gives evaluator test windows (Tables
            I, IV; e.g. other drivers and seeds); None: the held-out episodes of ``eval_data``.
        tables: which of :data:`TABLES` to make.
        guided: copilot tables with safety-guided plans (and the default copilot also unguided); False: unguided.
        dynamics: bicycle-model JSON of F_hat for rollouts, the certificate check and guidance
            (None: ``BicycleModel.default()``).
        fit_dynamics: first identify F_hat on both stores (``out/bicycle_fitted.json``) and use it instead.
        seed: seed of splits, initialisations and sampling.
        threads: torch threads.
        progress: progress bars.
    """

    out: Path
    budget: str = "quick"
    overrides: dict[str, int] = field(default_factory=dict)
    eval_data: Path = Path("data/eval.zarr")
    copilot_data: Path = Path("data/copilot.zarr")
    test_data: Path | None = None
    tables: tuple[str, ...] = TABLES
    guided: bool = True
    dynamics: Path | None = None
    fit_dynamics: bool = False
    seed: int = 0
    threads: int = 1
    progress: bool = True

    def __post_init__(self) -> None:
        for name in ("out", "eval_data", "copilot_data"):
            object.__setattr__(self, name, Path(getattr(self, name)))
        if self.test_data is not None:
            object.__setattr__(self, "test_data", Path(self.test_data))
        object.__setattr__(self, "tables", tuple(self.tables))
        if self.budget not in BUDGETS:
            raise ValueError(f"budget must be one of {sorted(BUDGETS)}, got {self.budget!r}")
        unknown = set(self.overrides) - set(OVERRIDES)
        if unknown:
            raise ValueError(f"overrides {sorted(unknown)} are not budget fields; expected some of {list(OVERRIDES)}")
        bad = set(self.tables) - set(TABLES)
        if bad or not self.tables:
            raise ValueError(f"tables must be some of {TABLES}, got {self.tables!r}")
        self.resolved_budget()  # a bad override is refused here, by name

    @property
    def training_stores(self) -> tuple[Path, ...]:
        """The stores the run trains on: the human store, and the expert store for Tables II and V or
        ``fit_dynamics``."""
        copilot = (self.copilot_data,) if self.fit_dynamics or {"2", "5"} & set(self.tables) else ()
        return tuple(dict.fromkeys((self.eval_data, *copilot)))

    @property
    def stores(self) -> tuple[Path, ...]:
        """Every store the run reads: :attr:`training_stores` and ``test_data``."""
        test = () if self.test_data is None else (self.test_data,)
        return tuple(dict.fromkeys((*self.training_stores, *test)))

    def resolved_budget(self) -> AblationBudget:
        """The preset with the overrides applied."""
        return AblationBudget(**{**asdict(BUDGETS[self.budget]), **self.overrides,
                                 "channels": tuple(BUDGETS[self.budget].channels)})

    def command(self) -> str:
        """The ``dsafe ablate`` command line of this run (recorded in ``ablate.json``)."""
        argv = ["--out", str(self.out), "--budget", self.budget]
        for k in OVERRIDES:
            if k in self.overrides:
                argv += [override_flag(k), str(self.overrides[k])]
        argv += ["--eval-data", str(self.eval_data), "--copilot-data", str(self.copilot_data)]
        argv += [] if self.test_data is None else ["--test-data", str(self.test_data)]
        argv += ["--tables", *self.tables, "--seed", str(self.seed)]
        if self.fit_dynamics:
            argv.append("--fit-dynamics")
        elif self.dynamics:
            argv += ["--dynamics", str(self.dynamics)]
        return "dsafe ablate " + " ".join(argv + ([] if self.guided else ["--no-guided"]))

    def record(self) -> dict[str, Any]:
        """What ``ablate.json`` keeps of the run's settings (with the torch version and the machine)."""
        import platform

        import torch

        dynamics = "fitted by dsafe fit-dynamics on both stores" if self.fit_dynamics else \
            (str(self.dynamics) if self.dynamics else "BicycleModel.default()")
        return {"command": self.command(), "budget_name": self.budget, "budget": asdict(self.resolved_budget()),
                "tables": list(self.tables), "guided": self.guided, "seed": self.seed,
                "eval_data": str(self.eval_data), "copilot_data": str(self.copilot_data),
                "test_data": None if self.test_data is None else str(self.test_data), "dynamics": dynamics,
                "trial_guidance": asdict(TRIAL_GUIDANCE),
                "torch_threads": self.threads, "torch": torch.__version__,
                "machine": platform.processor() or platform.machine()}


# ------------------------------------------------------------------ training and measuring
class _Runner:
    """Trains and measures the variants of one run, each stage skipped when its output is there."""

    def __init__(self, config: AblationConfig) -> None:
        from dsafe_agents.surrogate import BicycleModel

        self.c, self.b = config, config.resolved_budget()
        self.out = config.out
        self.cache = self.out / "latent_cache"
        self.walls: dict[str, float] = {}
        dynamics = self._fitted_dynamics() if config.fit_dynamics else config.dynamics
        self.dynamics = BicycleModel.load(dynamics) if dynamics else BicycleModel.default()

    def _fitted_dynamics(self) -> Path:
        from dsafe_agents.surrogate import FitConfig
        from dsafe_agents.training.surrogate_fit import SurrogateJob, fit_surrogate_job

        path = self.out / "bicycle_fitted.json"
        if not path.is_file():
            t0 = time.perf_counter()
            fit_surrogate_job(SurrogateJob(data=self.c.training_stores, out=path,
                                           fit=FitConfig(seed=self.c.seed), progress=self.c.progress))
            self.walls["fit-dynamics"] = time.perf_counter() - t0
        return path

    def _train_config(self, **kw: Any) -> Any:
        from dsafe_agents.training import TrainConfig

        return TrainConfig(val_every=0, seed=self.c.seed, progress=self.c.progress, **kw)

    def encoder(self) -> Path:
        """The shared encoder's checkpoint (trained on both stores unless it is there)."""
        from dsafe_agents.training.jobs import ENCODER_TRAINING, EncoderJob, train_encoder_job

        path = self.out / "encoder" / "encoder.pt"
        if not path.is_file():
            t0 = time.perf_counter()
            train = self._train_config(steps=self.b.encoder_steps, batch_size=min(ENCODER_MAX_BATCH,
                                                                                 self.b.batch_size),
                                       lr=ENCODER_TRAINING["lr"])
            train_encoder_job(EncoderJob(data=self.c.training_stores, out=path.parent,
                                         max_images=self.b.encoder_images, train=train))
            self.walls["train/encoder"] = time.perf_counter() - t0
        return path

    def train(self, role: str, backbone: str, variant: Variant) -> Path:
        """Train one variant (skipped if its checkpoint exists); return the checkpoint."""
        from dsafe_agents.training.jobs import PolicyJob, train_policy_job

        folder = self.out / role / f"{backbone}_{variant.name}"
        ckpt = folder / f"{role}.pt"
        if ckpt.is_file():
            return ckpt
        vision = variant.switches.get("use_vision", True)
        job = PolicyJob(role=role, backbone=backbone, out=folder, t_obs=variant.t_obs, t_pred=variant.t_pred,
                        data=self.c.eval_data if role == "evaluator" else self.c.copilot_data,
                        encoder=self.encoder() if vision else None, val_fraction=self.b.val_fraction,
                        latent_cache=self.cache, channels=self.b.channels, **variant.switches,
                        train=self._train_config(steps=self.b.steps, batch_size=self.b.batch_size, lr=self.b.lr))
        print(f"\n=== train {role} {backbone}_{variant.name}", flush=True)
        t0 = time.perf_counter()
        train_policy_job(job)
        self.walls[f"train/{role}/{backbone}_{variant.name}"] = time.perf_counter() - t0
        return ckpt

    def measure(self, role: str, key: str, ckpt: Path, guided: bool = False) -> dict[str, Any]:
        """Component metrics of one checkpoint (cached as ``records/<role>_<key>.json``)."""
        import torch

        from dsafe_agents.data.store import open_store
        from dsafe_agents.evaluation.component_metrics import copilot_trials, evaluator_metrics
        from dsafe_agents.loading import load_policy
        from dsafe_agents.training.jobs import write_json

        rec_path = self.out / "records" / f"{role}_{key}.json"
        if rec_path.is_file():
            return json.loads(rec_path.read_text())
        model = load_policy(ckpt, role)
        test = self.c.test_data if role == "evaluator" else None
        root = open_store(test or self.c.eval_data)
        t0 = time.perf_counter()
        torch.manual_seed(self.c.seed)
        common = {"seed": self.c.seed, "latent_cache": self.cache, "dynamics": self.dynamics,
                  "progress": self.c.progress}
        if role == "evaluator":
            m = evaluator_metrics(model, test or self.c.eval_data, root, windows=self.b.eval_windows,
                                  samples=self.b.samples, episodes="val" if test is None else "all", **common)
        else:
            m = copilot_trials(model, self.c.eval_data, root, tracks=self.b.tracks, trials=self.b.trials,
                               guided=guided, guidance=TRIAL_GUIDANCE, **common)
        wall = time.perf_counter() - t0
        self.walls[f"eval/{role}/{key}"] = wall
        rec = {"role": role, "key": key, "checkpoint": str(ckpt), "backbone": getattr(model, "KIND", "diffusion"),
               "config": model.config.to_dict(), "train_wall_s": model.train_info.get("wall_s"),
               "train_windows": model.train_info.get("train_windows"), "eval_wall_s": wall, **m}
        write_json(rec, rec_path)
        keys = ("minADE_K", "minAOE_K", "f1", "collision_rate", "off_road_rate", "sample_time_s")
        print(f"--- {role} {key}: " + ", ".join(f"{k} {rec[k]:.4f}" for k in keys if k in rec), flush=True)
        return rec


# ------------------------------------------------------------------ tables
def _pm(m: float, s: float | None = None, nd: int = 2) -> str:
    if m != m:  # NaN
        return "n/a"
    return f"{m:.{nd}f}" if s is None else f"{m:.{nd}f} ± {s:.{nd}f}"


def _ms(x: float) -> str:
    return f"{x:.3f}"


def _evaluator_row(label: str, horizon: str | None, r: dict) -> str:
    cells = [label] + ([horizon] if horizon else []) + [
        _pm(r["minADE_K"], r["minADE_K_std"]), _pm(r["minAOE_K"], r["minAOE_K_std"]),
        f"{_ms(r['sample_time_s'])} ± {_ms(r['sample_time_s_std'])}"]
    return "| " + " | ".join(cells) + " |"


def _copilot_row(label: str, horizon: str | None, r: dict) -> str:
    cells = [label] + ([horizon] if horizon else []) + [
        _pm(r["f1"]), _pm(r["collision_rate"], r["collision_rate_std"]),
        _pm(r["off_road_rate"], r["off_road_rate_std"]),
        f"{_ms(r['sample_time_s'])} ± {_ms(r['sample_time_s_std'])}",
        f"{r['tp']}/{r['fp']}/{r['fn']}/{r['tn']}"]
    return "| " + " | ".join(cells) + " |"


EV_HEAD = "minADE-K ↓ | minAOE-K (rad) ↓ | Comput. (s) ↓ |"
CO_HEAD = "F1 ↑ | Collision ↓ | Off-Rd. ↓ | Comput. (s) ↓ | TP/FP/FN/TN |"


def _ablation_tables(recs: dict[str, dict], budget: AblationBudget, guided: bool) -> list[str]:
    """Tables I and II: the diffusion variants."""
    g = "_guided" if guided else ""
    out = []
    if any(k.startswith("evaluator_diffusion") for k in recs):
        out += ["**Table I: evaluator ablations** (diffusion; minADE/minAOE over K = "
                f"{budget.samples} samples, mean ± std over held-out tracks)", "",
                "| Evaluator | Horizon Obs/Pred | " + EV_HEAD, "|---|---|---|---|---|"]
        for v in EVALUATOR_VARIANTS:
            r = recs.get(f"evaluator_diffusion_{v.name}")
            if r:
                out.append(_evaluator_row(v.label, f"{v.t_obs}/{v.t_pred}", r))
        out.append("")
    if any(k.startswith("copilot_diffusion") for k in recs):
        kind = "plans guided by Eq. 12 alone (ρ = 1)" if guided else "unguided plans"
        out += [f"**Table II: copilot ablations** (diffusion, {kind}; {budget.tracks} tracks × {budget.trials} "
                "trials; rates mean ± std over tracks)", "",
                "| Copilot | Horizon Obs/Pred | " + CO_HEAD, "|---|---|---|---|---|---|---|"]
        for v in COPILOT_VARIANTS:
            r = recs.get(f"copilot_diffusion_{v.name}{g}")
            if r:
                out.append(_copilot_row(v.label, f"{v.t_obs}/{v.t_pred}", r))
        out.append("")
    return out


def _baseline_tables(recs: dict[str, dict], guided: bool) -> list[str]:
    """Tables IV and V: diffusion against the baselines."""
    out = []
    if any(k.startswith("evaluator_") and "diffusion" not in k for k in recs):
        out += ["**Table IV: evaluator, diffusion against the baselines** (20/30)", "",
                "| Evaluator | " + EV_HEAD, "|---|---|---|---|"]
        rows = [("diffusion_default", "Ours")] + [(f"{b}_default", lab) for b, lab in BASELINE_ROWS]
        for key, label in rows:
            r = recs.get(f"evaluator_{key}")
            if r:
                out.append(_evaluator_row(label, None, r))
        ours = recs.get("evaluator_diffusion_default")
        if ours:  # the constant-command extrapolation, on the same windows and surrogate
            out.append(f"| Held command | {_pm(ours['hold_last_action_ADE'])} | {_pm(ours['hold_last_action_AOE'])} "
                       "| 0 |")
        out.append("")
    if any(k.startswith("copilot_") and "diffusion" not in k for k in recs):
        out += ["**Table V: copilot, diffusion against the baselines** (10/15; baselines sample plainly, they have "
                "no guidance)", "", "| Copilot | " + CO_HEAD, "|---|---|---|---|---|---|"]
        rows = ([("diffusion_default_guided", "Ours (guided)")] if guided else []) + \
            [("diffusion_default", "Ours (unguided)")] + [(f"{b}_default", lab) for b, lab in BASELINE_ROWS]
        for key, label in rows:
            r = recs.get(f"copilot_{key}")
            if r:
                out.append(_copilot_row(label, None, r))
        out.append("")
    return out


def unsafe_by_instant(rec: dict[str, Any]) -> dict[str, tuple[int, int]]:
    """A copilot record's executed plans that left the road or collided, as ``(unsafe, trials)``, at the ``risky``
    trial instants (the human's own recorded next ``t_pred`` steps were unsafe) and at the ``calm`` ones."""
    trial = rec["per_trial"]
    risky = np.asarray(trial["risky"], dtype=bool)
    unsafe = np.asarray(trial["off_road"], dtype=bool) | np.asarray(trial["collision"], dtype=bool)
    return {name: (int(unsafe[where].sum()), int(where.sum())) for name, where in (("risky", risky), ("calm", ~risky))}


def _instant_rates(rec: dict[str, Any]) -> tuple[str, str]:
    """The cells of :func:`unsafe_by_instant`: rate (unsafe/trials) at risky and at calm instants."""
    counts = unsafe_by_instant(rec)
    return tuple(f"{bad / n:.2f} ({bad}/{n})" if n else "n/a" for bad, n in (counts["risky"], counts["calm"]))


def _trial_breakdown(recs: dict[str, dict]) -> list[str]:
    """The copilot trials split by instant: where the human's own recorded next ``t_pred`` steps were unsafe
    (risky) and where they were not (calm); a plan that fails at a calm instant is the copilot's doing."""
    rows = [(k, r) for k, r in recs.items() if k.startswith("copilot_") and "per_trial" in r]
    if not rows:
        return []
    out = ["**Copilot trials by instant** (executed plans that left the road or collided; risky: the human's own "
           "recorded next t_pred steps were unsafe; calm: they were not)", "",
           "| Copilot record | Unsafe at risky instants | Unsafe at calm instants |", "|---|---|---|"]
    for key, r in rows:
        risky, calm = _instant_rates(r)
        out.append(f"| {key.removeprefix('copilot_')} | {risky} | {calm} |")
    return out + [""]


def tables_markdown(recs: dict[str, dict], budget: AblationBudget, guided: bool) -> str:
    """The four Markdown tables from the records (keys ``<role>_<backbone>_<name>[_guided]``), and the copilot
    trials split by instant."""
    return "\n".join(_ablation_tables(recs, budget, guided) + _baseline_tables(recs, guided) + _trial_breakdown(recs))


# ------------------------------------------------------------------ the run
def jobs(config: AblationConfig) -> list[tuple[str, str, Variant, bool]]:
    """``(role, backbone, variant, guided)`` of every checkpoint the tables need, in training order."""
    want = set(config.tables)
    out: list[tuple[str, str, Variant, bool]] = []
    if "1" in want or "4" in want:
        out += [("evaluator", "diffusion", v, False) for v in (EVALUATOR_VARIANTS if "1" in want
                                                               else EVALUATOR_VARIANTS[:1])]
    if "4" in want:
        out += [("evaluator", b, EVALUATOR_VARIANTS[0], False) for b, _ in BASELINE_ROWS]
    if "2" in want or "5" in want:
        out += [("copilot", "diffusion", v, config.guided) for v in (COPILOT_VARIANTS if "2" in want
                                                                     else COPILOT_VARIANTS[:1])]
    if "5" in want:
        out += [("copilot", b, COPILOT_VARIANTS[0], False) for b, _ in BASELINE_ROWS]
    return out


def _write_text(path: Path, text: str) -> None:
    tmp = path.with_name(f".{path.name}.tmp")
    tmp.write_text(text)
    tmp.replace(path)


def train_and_measure(job: tuple[str, str, Variant, bool], config: AblationConfig) -> dict[str, Any]:
    """Train one checkpoint of the tables and measure it (a job of :func:`~dsafe_agents.executors.run_jobs`).

    ``job`` is ``(role, backbone, variant, guided)``; returns its records (``records``, keyed as the
    tables read them) and the wall times of the stages it ran (``walls``). The encoder and the fitted
    ``F_hat`` must already be in ``config.out``.
    """
    role, backbone, variant, guided = job
    r = _Runner(config)
    ckpt = r.train(role, backbone, variant)
    key = f"{backbone}_{variant.name}"
    recs = {}
    if guided:
        recs[f"{role}_{key}_guided"] = r.measure(role, f"{key}_guided", ckpt, guided=True)
    if not guided or variant.name == "default":
        recs[f"{role}_{key}"] = r.measure(role, key, ckpt)
    return {"records": recs, "walls": r.walls}


def _warm_latent_cache(r: _Runner) -> None:
    """Encode both stores once, before the workers start, so that no two of them encode the same store."""
    from dsafe_agents.data.store import open_store
    from dsafe_agents.models import VisualAutoencoder
    from dsafe_agents.training.data import store_latents

    encoder = VisualAutoencoder.load(r.encoder())
    for store in r.c.stores:
        store_latents(encoder, open_store(store), store, r.cache, r.c.progress)


def run_ablation(config: AblationConfig, *, executor: Any = "local") -> dict[str, Any]:
    """Train and measure every variant of ``config`` into ``config.out``; returns ``ablate.json``'s content
    with the tables (``"tables_md"``) and the records (``"records"``).

    The encoder and ``F_hat`` are made here first; then every checkpoint is a job
    (:func:`train_and_measure`) on ``executor`` (a backend name or an
    :class:`~dsafe_agents.executors.Executor`), several at once on ``processes`` or ``ray``. The workers write
    into ``config.out``, so on a Ray cluster it and the stores must be on a filesystem every node shares.

    Raises:
        FileNotFoundError: a store that does not exist (before anything is written).
        JobsFailed: checkpoints that failed, after the others were trained, measured and written.
    """
    import dataclasses

    import torch

    from dsafe_agents.executors import as_executor, run_jobs

    for p in config.stores:
        if not p.exists():
            raise FileNotFoundError(f"store not found: {p}")
    executor = as_executor(executor)
    torch.set_num_threads(config.threads)
    record = config.record()
    print("ablation config:", json.dumps(record, indent=2), flush=True)
    config.out.mkdir(parents=True, exist_ok=True)
    r = _Runner(config)
    t_start = time.perf_counter()
    _warm_latent_cache(r)
    recs: dict[str, dict] = {}
    worker_config = config if executor.name == "local" else dataclasses.replace(config, progress=False)
    todo = [((job[0], f"{job[1]}_{job[2].name}"), job) for job in jobs(config)]
    try:
        for _, done in run_jobs(train_and_measure, todo, executor=executor, shared=worker_config,
                                progress=config.progress and executor.name != "local", desc="ablation",
                                unit="model"):
            recs.update(done["records"])
            r.walls.update(done["walls"])
            _write_text(config.out / "tables.md", tables_markdown(recs, r.b, config.guided))  # partial, as they come
    finally:
        md = tables_markdown(recs, r.b, config.guided)
        _write_text(config.out / "tables.md", md)
        meta = _write_meta(config.out / "ablate.json", record, r.walls, time.perf_counter() - t_start)
    return {**meta, "tables_md": md, "records": recs}


def _write_meta(path: Path, record: dict[str, Any], walls: dict[str, float], wall: float) -> dict[str, Any]:
    """``ablate.json``: the settings, this invocation's wall time and every stage's, of earlier invocations too."""
    from dsafe_agents.training.jobs import write_json

    prev = json.loads(path.read_text()) if path.is_file() else {}
    walls = {**prev.get("stage_wall_s", {}), **walls}
    meta = {"config": record, "wall_s_this_invocation": wall, "stage_wall_s": walls,
            "stage_wall_s_total": sum(walls.values())}
    write_json(meta, path)
    return meta
