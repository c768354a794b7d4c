"""Rebuild everything from scratch: datasets, encoder, surrogate, evaluator, copilot, their metrics, the benchmark.

:func:`run_pipeline` runs the stages of a :class:`PipelineConfig` into its run folder ``out``; each stage is
skipped when its output exists and loads, so an interrupted run resumes where it stopped:

1. ``data/copilot.zarr``: D_copilot, styled-expert demonstrations (``expert:styled``: a driving style
   drawn per episode, ``dsafe_agents/drivers/styled.py``), curated (only safe episodes), then the same expert's
   recoveries from off-nominal standstill starts (track seeds 5000+, :mod:`dsafe_agents.data.starts`): near an
   obstacle or the edge and angled to the road, where a takeover may leave the car;
2. ``data/eval.zarr``: D_eval, a mix of human presets (``aggressive`` is held out of it, so the
   benchmark measures a human the evaluator never saw);
3. ``encoder/encoder.pt``: the visual autoencoder on both datasets;
4. ``bicycle.json``: the surrogate F_hat fitted on both datasets, and ``recovery_surrogate.pt``: the recovery
   check's learned surrogate on drives with recovery manoeuvres mixed in (track seeds 3000+);
5. ``copilot/copilot.pt`` and ``evaluator/evaluator.pt``, and ``evaluator_student/student.pt``, the evaluator's
   2-step student (``dsafe train student``); the later stages run the models the shipped ``models`` section names;
6. ``eval/``: component metrics (minADE/minAOE, rollout safety);
7. ``trigger/``: the trigger calibrated in closed loop on validation drives (track seeds 50000+): its
   trade-off curve and the chosen operating point (``trigger.json``, ``config.json``);
8. ``drives/``: the primary table on unseen track seeds (100000+): every driver alone and assisted with
   that trigger (failures prevented and introduced, false takeovers, the copilot's share, lead time);
9. ``handover/``: Table III, the handover methods on the same seeds with that trigger;
10. ``handover_forced/``: the same episodes handed over :data:`FORCED_LEAD` seconds before the unassisted
    human fails: the handover mechanisms under imminent danger.

``manifest.json`` records the command, the size, seeds, code revision, each stage's equivalent ``dsafe``
command line and wall time, the datasets' sizes and the measured metrics. ``dsafe pipeline`` is its command
line, ``dsafe ship --run`` ships its models.
"""

from __future__ import annotations

import json
import time
from collections.abc import Callable
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

from dsafe_agents.devices import check_device


@dataclass(frozen=True)
class PipelineSize:
    """How big every stage is.

    Attributes:
        copilot_eps / eval_eps: episodes of D_copilot / D_eval.
        encoder_steps / policy_steps: optimiser steps of the encoder / of each policy.
        student_steps: optimiser steps of the evaluator's few-step student.
        bench_eps / bench_steps: benchmark track seeds per human / step limit per episode.
        max_images: the encoder's training images.
        eval_windows: test windows of the component metrics.
        calib_eps / calib_steps: trigger-calibration track seeds per driver / steps per drive.
        calib_lookaheads / calib_thresholds: the recoverability trigger's lookaheads (the calibrated curve) and
            the paper's trigger's η values (drawn beside it; empty: not run).
        drive_eps / drive_steps: track seeds per driver / steps per drive of the primary table.
        surrogate_seeds / surrogate_steps: track seeds per calibration driver / steps per drive of the recovery
            check's learned surrogate (its drives with recovery manoeuvres mixed in).
        recovery_eps / recovery_steps: D_copilot's recoveries from off-nominal starts / steps of each.
        figures: draw the benchmark's figures (ρ sweeps, traces, GIF).
    """

    copilot_eps: int
    eval_eps: int
    encoder_steps: int
    policy_steps: int
    student_steps: int
    bench_eps: int
    bench_steps: int
    max_images: int
    eval_windows: int
    calib_eps: int
    calib_steps: int
    calib_lookaheads: tuple[int, ...]
    calib_thresholds: tuple[float, ...]
    drive_eps: int
    drive_steps: int
    surrogate_seeds: int
    surrogate_steps: int
    recovery_eps: int
    recovery_steps: int
    figures: bool


SIZES = {
    "quick": PipelineSize(copilot_eps=6, eval_eps=8, encoder_steps=80, policy_steps=120, student_steps=20, bench_eps=1,
                          bench_steps=150, max_images=2000, eval_windows=32, calib_eps=1, calib_steps=80,
                          calib_lookaheads=(2,), calib_thresholds=(), drive_eps=1, drive_steps=80, surrogate_seeds=1,
                          surrogate_steps=120, recovery_eps=2, recovery_steps=30, figures=False),
    "default": PipelineSize(copilot_eps=150, eval_eps=120, encoder_steps=2000, policy_steps=8000, student_steps=3000,
                            bench_eps=20,
                            bench_steps=600, max_images=20000, eval_windows=200, calib_eps=12, calib_steps=400,
                            calib_lookaheads=(0, 1, 2, 3, 4, 5), calib_thresholds=(0.5, 0.7, 0.9), drive_eps=30,
                            drive_steps=400, surrogate_seeds=60, surrogate_steps=400, recovery_eps=300,
                            recovery_steps=60, figures=True),
}
COPILOT_DRIVER = "expert:styled"  # the expert with a driving style drawn per episode (a broad D_copilot)
EVAL_HUMANS = ("human:careful", "human:average", "human:novice", "human:distracted")
BENCH_HUMANS = ("distracted", "aggressive", "novice")
FORCED_LEAD = 0.4  # s: the handover-under-imminent-danger table hands over this long before the unassisted failure
COPILOT_SEED, EVAL_SEED = 1000, 2000  # first collection seeds of the datasets (plus the pipeline's seed)
RECOVERY_SEED = 5000  # first track seed of D_copilot's recoveries from off-nominal starts (plus the pipeline's seed)
# roles trained to the EMA weights of their lowest validation loss: the evaluator's (from step ~4000 of 8000 on D_eval,
# its validation loss rises again)
KEEP_BEST = ("evaluator",)


@dataclass(frozen=True, kw_only=True)
class PipelineConfig:
    """Settings of one pipeline run.

    Attributes:
        out: run folder (created; resumed when it exists).
        size: ``"quick"`` (a smoke test, minutes) or ``"default"`` (what the shipped models were built with).
        seed: base seed of collection and training.
        workers: worker processes of the collections, the calibration and the benchmark.
        skip_benchmark: stop after the trigger calibration.
        threads: torch threads of this process (1 is fastest for these small models).
        progress: progress bars of the collections and the benchmarks.
        device: where the encoder and the policies train (``TrainConfig.device``: auto, cpu, cuda, cuda:N).
    """

    out: Path
    size: str = "default"
    seed: int = 0
    workers: int = 2
    skip_benchmark: bool = False
    threads: int = 1
    progress: bool = True
    device: str = "auto"

    def __post_init__(self) -> None:
        object.__setattr__(self, "out", Path(self.out))
        check_device(self.device, "pipeline device")
        if self.size not in SIZES:
            raise ValueError(f"size must be one of {sorted(SIZES)}, got {self.size!r}")
        for name in ("workers", "threads"):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, int) or v < 1:
                raise ValueError(f"{name} must be an integer >= 1, got {v!r}")
        if isinstance(self.seed, bool) or not isinstance(self.seed, int) or self.seed < 0:
            raise ValueError(f"seed must be an integer >= 0, got {self.seed!r}")

    @property
    def sizes(self) -> PipelineSize:
        return SIZES[self.size]

    def command(self) -> str:
        """The ``dsafe pipeline`` command line of this run (the manifest's ``command``)."""
        return f"dsafe pipeline --out {self.out} --budget {self.size} --seed {self.seed}"


class StageError(RuntimeError):
    """A stage of the pipeline failed; the message names it."""


@dataclass(frozen=True)
class Stage:
    """One stage: its name, whether its output exists and loads, how to make it, its ``dsafe`` command line, and
    what it adds to the manifest's metrics afterwards (also when it was skipped)."""

    name: str
    done: Callable[[], bool]
    make: Callable[[], Any]
    argv: list[str]
    record: Callable[[dict[str, Any]], None] = field(default=lambda metrics: None)


@dataclass(frozen=True)
class RunPaths:
    """The outputs of a run folder."""

    out: Path

    @property
    def copilot_data(self) -> Path:
        return self.out / "data" / "copilot.zarr"

    @property
    def eval_data(self) -> Path:
        return self.out / "data" / "eval.zarr"

    @property
    def encoder(self) -> Path:
        return self.out / "encoder" / "encoder.pt"

    @property
    def dynamics(self) -> Path:
        return self.out / "bicycle.json"

    @property
    def recovery_surrogate(self) -> Path:
        return self.out / "recovery_surrogate.pt"

    @property
    def latent_cache(self) -> Path:
        return self.out / "latent_cache"

    @property
    def trigger(self) -> Path:
        return self.out / "trigger" / "trigger.json"

    def policy(self, role: str) -> Path:
        return self.out / role / f"{role}.pt"

    def student(self, role: str) -> Path:
        """The few-step student of ``role``'s policy (``dsafe train student``)."""
        return self.out / f"{role}_student" / "student.pt"

    def model(self, role: str, shipped_name: str) -> Path:
        """The run's checkpoint that ships as ``shipped_name`` (``models`` section): the policy or its student."""
        return self.student(role) if shipped_name == f"{role}_student.pt" else self.policy(role)

    def metrics(self, role: str) -> Path:
        return self.out / "eval" / f"eval_{role}.json"

    def data_of(self, role: str) -> Path:
        return self.eval_data if role == "evaluator" else self.copilot_data


def loads(path: Path, loader: Callable[[Path], Any]) -> bool:
    """Whether ``path`` exists and ``loader`` reads it without a ValueError, OSError or RuntimeError."""
    if not path.exists():
        return False
    try:
        loader(path)
        return True
    except (ValueError, OSError, RuntimeError):
        return False


def _has_episodes(n: int) -> Callable[[Path], None]:
    from dsafe_agents.data.store import open_store

    def check(p: Path) -> None:
        if open_store(p)["meta/episode_ends"].shape[0] < n:
            raise ValueError(f"{p}: fewer than {n} episodes")

    return check


# ------------------------------------------------------------------ the stages
def _data_stages(config: PipelineConfig, paths: RunPaths) -> list[Stage]:
    from dsafe_agents.data.collect import CollectConfig, collect_dataset

    size, s = config.sizes, config.seed
    stages = []
    for name, path, drivers, episodes, seed, only_safe, starts, steps in (
        ("collect D_copilot", paths.copilot_data, (COPILOT_DRIVER,), size.copilot_eps, COPILOT_SEED + s, True, None,
         None),
        ("collect D_copilot recoveries", paths.copilot_data, (COPILOT_DRIVER,), size.recovery_eps, RECOVERY_SEED + s,
         True, "off_nominal", size.recovery_steps),
        ("collect D_eval", paths.eval_data, EVAL_HUMANS, size.eval_eps, EVAL_SEED + s, False, None, None),
    ):
        cfg = CollectConfig(out=path, drivers=drivers, episodes=episodes, seed=seed, only_safe=only_safe,
                            progress=config.progress, executor=_sweep(config, None).executor(), starts=starts,
                            max_steps=steps)
        argv = ["collect", "--drivers", ",".join(drivers), "--episodes", str(episodes),
                *(["--only-safe"] if only_safe else []),
                "--seed", str(seed), "--out", str(path), "--workers", str(config.workers)]
        if starts is not None:
            argv += ["--starts", "off-nominal", "--max-steps", str(steps)]
        total = episodes + (size.copilot_eps if starts is not None else 0)  # the recoveries follow D_copilot's
        stages.append(Stage(name, lambda p=path, n=total: loads(p, _has_episodes(n)),
                            lambda c=cfg: collect_dataset(c), argv))
    return stages


def _model_stages(config: PipelineConfig, paths: RunPaths) -> list[Stage]:
    from dsafe_agents.copilot import Copilot
    from dsafe_agents.evaluator import Evaluator
    from dsafe_agents.models.encoder import VisualAutoencoder
    from dsafe_agents.surrogate import BicycleModel, FitConfig
    from dsafe_agents.training import TrainConfig
    from dsafe_agents.training.jobs import (
        ENCODER_TRAINING,
        POLICY_TRAINING,
        EncoderJob,
        PolicyJob,
        train_encoder_job,
        train_policy_job,
    )
    from dsafe_agents.training.surrogate_fit import SurrogateJob, fit_surrogate_job

    size, s = config.sizes, config.seed
    cop, evd, enc, dyn, cache = paths.copilot_data, paths.eval_data, paths.encoder, paths.dynamics, paths.latent_cache
    enc_job = EncoderJob(data=(cop, evd), out=enc.parent, max_images=size.max_images,
                         train=TrainConfig(**{**ENCODER_TRAINING, "steps": size.encoder_steps, "seed": s,
                                              "progress": False, "device": config.device}))
    stages = [
        Stage("train encoder", lambda: loads(enc, VisualAutoencoder.load), lambda: train_encoder_job(enc_job),
              ["train", "encoder", "--data", str(cop), str(evd), "--out", str(enc.parent), "--train-steps",
               str(size.encoder_steps), "--max-images", str(size.max_images), "--seed", str(s), "--device",
               config.device, "--no-progress"]),
        Stage("fit dynamics", lambda: loads(dyn, BicycleModel.load),
              lambda: fit_surrogate_job(SurrogateJob(data=(cop, evd), out=dyn, fit=FitConfig(seed=s), progress=False)),
              ["fit-dynamics", "--data", str(cop), str(evd), "--out", str(dyn), "--seed", str(s), "--no-progress"]),
        _recovery_surrogate_stage(config, paths),
    ]
    for role, loader in (("copilot", Copilot.load), ("evaluator", Evaluator.load)):
        ckpt, data, best = paths.policy(role), paths.data_of(role), role in KEEP_BEST
        job = PolicyJob(role=role, data=data, encoder=enc, out=ckpt.parent, latent_cache=cache,
                        train=TrainConfig(**{**POLICY_TRAINING, "steps": size.policy_steps, "seed": s,
                                             "keep_best": best, "progress": False, "device": config.device}))
        stages.append(Stage(f"train {role}", lambda c=ckpt, ld=loader: loads(c, ld),
                            lambda j=job: train_policy_job(j),
                            ["train", role, "--data", str(data), "--encoder", str(enc), "--out", str(ckpt.parent),
                             "--train-steps", str(size.policy_steps), "--seed", str(s), "--latent-cache", str(cache),
                             *(["--keep-best"] if best else []), "--device", config.device, "--no-progress"]))
    stages.append(_student_stage(config, paths, "evaluator", Evaluator.load))
    return stages


def _recovery_surrogate_stage(config: PipelineConfig, paths: RunPaths) -> Stage:
    """The recoverability check's learned surrogate on drives with recovery manoeuvres (track seeds 3000+)."""
    from dsafe_agents.controller import SharedAutonomyConfig
    from dsafe_agents.data.manoeuvres import FIRST_SEED
    from dsafe_agents.evaluation.trigger_calibration import CALIBRATION_DRIVERS
    from dsafe_agents.learned_surrogate import LearnedSurrogate, LearnedSurrogateFit, fit_recovery_surrogate_job

    size, out = config.sizes, paths.recovery_surrogate
    seeds = range(FIRST_SEED, FIRST_SEED + size.surrogate_seeds)

    def fit() -> None:
        family = SharedAutonomyConfig().trigger.recovery.manoeuvres().numpy()
        fit_recovery_surrogate_job(out, drivers=CALIBRATION_DRIVERS, seeds=seeds, steps=size.surrogate_steps,
                                   family=family, fit=LearnedSurrogateFit(seed=config.seed))

    return Stage("fit recovery surrogate", lambda: loads(out, LearnedSurrogate.load), fit,
                 ["fit-recovery-surrogate", "--out", str(out), "--episodes", str(size.surrogate_seeds),
                  "--max-steps", str(size.surrogate_steps), "--fit-seed", str(config.seed), "--no-progress"])


def with_run_surrogate(assist: Any, paths: RunPaths) -> Any:
    """``assist`` with the recoverability check on the run's own learned surrogate (when it names one)."""
    if assist.trigger.recovery.surrogate is None:
        return assist
    return assist.override({"trigger.recovery.surrogate": str(paths.recovery_surrogate)})


def _student_stage(config: PipelineConfig, paths: RunPaths, role: str, loader: Callable[[Path], Any]) -> Stage:
    """The few-step student of ``role``'s policy, distilled on its own data."""
    from dsafe_agents.training import TrainConfig
    from dsafe_agents.training.jobs import STUDENT_TRAINING, StudentJob, distill_student_job

    size, s = config.sizes, config.seed
    student, teacher, data = paths.student(role), paths.policy(role), paths.data_of(role)
    job = StudentJob(teacher=teacher, data=data, out=student.parent, latent_cache=paths.latent_cache,
                     train=TrainConfig(**{**STUDENT_TRAINING, "steps": size.student_steps, "seed": s,
                                          "progress": False, "device": config.device}))
    return Stage(f"distil {role} student", lambda: loads(student, loader), lambda: distill_student_job(job),
                 ["train", "student", "--teacher", str(teacher), "--data", str(data), "--out", str(student.parent),
                  "--train-steps", str(size.student_steps), "--seed", str(s), "--latent-cache",
                  str(paths.latent_cache),
                  "--device", config.device, "--no-progress"])


def _metric_stages(config: PipelineConfig, paths: RunPaths) -> list[Stage]:
    from dsafe_agents.controller import SharedAutonomyConfig
    from dsafe_agents.evaluation.component_report import ComponentEvalJob, evaluate_component

    size, stages = config.sizes, []
    for role in ("evaluator", "copilot"):
        metrics = paths.metrics(role)
        job = ComponentEvalJob(role=role, checkpoint=paths.policy(role), data=paths.data_of(role),
                               dynamics=paths.dynamics, windows=size.eval_windows, latent_cache=paths.latent_cache,
                               out=metrics.parent, progress=False)

        def record(m: dict[str, Any], role: str = role, path: Path = metrics) -> None:
            m[role] = json.loads(path.read_text())

        stages.append(Stage(f"eval {role}", metrics.exists, lambda j=job: evaluate_component(j),
                            ["eval", role, "--checkpoint", str(job.checkpoint), "--data", str(job.data),
                             "--dynamics", str(paths.dynamics), "--windows", str(size.eval_windows),
                             "--latent-cache", str(paths.latent_cache), "--out", str(metrics.parent),
                             "--no-progress"], record))

    def record_trigger(m: dict[str, Any]) -> None:
        calibrated = json.loads(paths.trigger.read_text())
        m["trigger"] = {"chosen": calibrated["chosen"], "rows": calibrated["rows"]}

    size = config.sizes
    shipped = SharedAutonomyConfig().models
    argv = ["calibrate-trigger", "--out", str(paths.trigger.parent),
            "--evaluator", str(paths.model("evaluator", shipped.evaluator)),
            "--copilot", str(paths.model("copilot", shipped.copilot)), "--dynamics", str(paths.dynamics), "--episodes",
            str(size.calib_eps), "--max-steps", str(size.calib_steps), "--lookaheads",
            ",".join(map(str, size.calib_lookaheads)), "--thresholds", ",".join(map(str, size.calib_thresholds)),
            "--workers", str(config.workers), "--no-progress"]
    stages.append(Stage("calibrate trigger", paths.trigger.exists, lambda: _calibrate(config, paths), argv,
                        record_trigger))
    return stages


def _run_models(paths: RunPaths, assist: Any) -> tuple[Any, Any, Any]:
    """The run's evaluator, copilot and surrogate: the policies or their students, as ``assist.models`` names them."""
    from dsafe_agents.copilot import Copilot
    from dsafe_agents.evaluator import Evaluator
    from dsafe_agents.surrogate import BicycleModel

    return (Evaluator.load(paths.model("evaluator", assist.models.evaluator)),
            Copilot.load(paths.model("copilot", assist.models.copilot)), BicycleModel.load(paths.dynamics))


def _sweep(config: PipelineConfig, store: Path | None) -> Any:
    from dsafe_agents.evaluation.sweeps import SweepOptions

    return SweepOptions.for_workers(config.workers, store=store, progress=config.progress)


def _calibrate(config: PipelineConfig, paths: RunPaths) -> dict[str, Any]:
    """The trigger calibration stage, with the run's models (closed loop)."""
    from dsafe_agents import configuration
    from dsafe_agents.controller import SharedAutonomyConfig
    from dsafe_agents.evaluation import plots
    from dsafe_agents.evaluation.trigger_calibration import (
        PAPER,
        RECOVERABILITY,
        CalibrationConfig,
        calibrate,
        replace_values,
    )

    size = config.sizes
    curves = [replace_values(RECOVERABILITY, size.calib_lookaheads)]
    if size.calib_thresholds:
        curves.append(replace_values(PAPER, size.calib_thresholds))
    cfg = CalibrationConfig(episodes=size.calib_eps, max_steps=size.calib_steps, curves=tuple(curves),
                            workers=config.workers, assist=with_run_surrogate(SharedAutonomyConfig(), paths))
    out = paths.trigger.parent
    out.mkdir(parents=True, exist_ok=True)
    tmp = out / ".calibration_config.json.tmp"
    tmp.write_text(json.dumps(configuration.to_dict(cfg), indent=1, default=str) + "\n")
    tmp.replace(out / "calibration_config.json")
    doc = calibrate(cfg, _run_models(paths, cfg.assist), out, _sweep(config, out / "jobs"))
    plots.plot_tradeoff(doc["rows"], doc["chosen"], out)
    chosen = doc["chosen"]
    print(f"[pipeline] trigger: {chosen['curve']} {chosen['parameter']} = {chosen['value']}")
    return doc


def _calibrated(paths: RunPaths) -> Any:
    """The shared-autonomy settings with the run's calibrated trigger."""
    from dsafe_agents.controller import SharedAutonomyConfig

    return SharedAutonomyConfig.from_dict(json.loads((paths.trigger.parent / "config.json").read_text()))


def _drives(config: PipelineConfig, paths: RunPaths) -> str:
    """The primary table with the run's models and calibrated trigger into ``out/drives``."""
    from dsafe_agents.evaluation.drives import DrivesConfig, run_drives, write_drives_report

    size = config.sizes
    cfg = DrivesConfig(episodes=size.drive_eps, max_steps=size.drive_steps, workers=config.workers,
                       assist=_calibrated(paths))
    out = paths.out / "drives"
    t0 = time.perf_counter()
    records = run_drives(cfg, _run_models(paths, cfg.assist), _sweep(config, out / "jobs"))
    return write_drives_report(out, records, cfg, time.perf_counter() - t0)


def _benchmark(config: PipelineConfig, paths: RunPaths, folder: str, *, assist: Any, forced_lead: float | None,
               figures: bool) -> dict[str, str]:
    """One Table III stage with the run's models into ``out/folder``; returns its tables."""
    from dsafe_agents.controller import HANDOVER_METHODS
    from dsafe_agents.evaluation.benchmark import BenchmarkConfig, run_benchmark
    from dsafe_agents.evaluation.report import FigureOptions, write_figures, write_report

    size = config.sizes
    cfg = BenchmarkConfig(episodes=size.bench_eps, humans=BENCH_HUMANS, methods=HANDOVER_METHODS,
                          max_steps=size.bench_steps, workers=config.workers, assist=assist, forced_lead=forced_lead)
    models, out = _run_models(paths, assist), paths.out / folder
    t0 = time.perf_counter()
    result = run_benchmark(cfg, models, _sweep(config, out / "jobs"))
    tables = write_report(out, result, cfg, time.perf_counter() - t0)
    if figures:
        write_figures(out, cfg, models, result, FigureOptions())
    return tables


def _benchmark_stages(config: PipelineConfig, paths: RunPaths) -> list[Stage]:
    """The primary drives table, Table III with the calibrated trigger, Table III under a forced lead."""
    from dsafe_agents.controller import SharedAutonomyConfig

    size = config.sizes
    shipped = SharedAutonomyConfig().models
    models = ["--evaluator", str(paths.model("evaluator", shipped.evaluator)),
              "--copilot", str(paths.model("copilot", shipped.copilot)),
              "--dynamics", str(paths.dynamics), "--workers", str(config.workers)]
    calibrated = ["--config", str(paths.trigger.parent / "config.json")]
    drives = ["benchmark", "--episodes", str(size.drive_eps), "--max-steps", str(size.drive_steps),
              "--handover-drivers", "", *models, *calibrated]
    handovers = ["benchmark", "--drivers", "", "--episodes", str(size.bench_eps), "--handover-drivers",
                 ",".join(f"human:{h}" for h in BENCH_HUMANS), "--methods", "all", "--handover-max-steps",
                 str(size.bench_steps), *models]
    stages = []
    for name, folder, table_name, key, argv, make in (
        ("drives benchmark", "drives", "drives.md", "drives", [*drives, "--no-figures"],
         lambda: _drives(config, paths)),
        ("handover benchmark", "handover", "table_iii.md", "table_iii",
         [*handovers, *calibrated, *([] if size.figures else ["--no-figures"])],
         lambda: _benchmark(config, paths, "handover", forced_lead=None, figures=size.figures,
                            assist=_calibrated(paths))),
        ("handover benchmark, forced lead", "handover_forced", "table_iii.md", "table_iii_forced_lead",
         [*handovers, "--forced-lead", str(FORCED_LEAD), "--no-figures", "--set",
          f"trigger.recovery.surrogate={paths.recovery_surrogate}"],
         lambda: _benchmark(config, paths, "handover_forced", forced_lead=FORCED_LEAD, figures=False,
                            assist=with_run_surrogate(SharedAutonomyConfig(), paths))),
    ):
        table = paths.out / folder / table_name

        def record(m: dict[str, Any], key: str = key, table: Path = table) -> None:
            m[key] = table.read_text()

        stages.append(Stage(name, table.exists, make, [*argv, "--out", str(table.parent)], record))
    return stages


def stages(config: PipelineConfig) -> list[Stage]:
    """Every stage of ``config``, in order."""
    paths = RunPaths(config.out)
    out = _data_stages(config, paths) + _model_stages(config, paths) + _metric_stages(config, paths)
    return out if config.skip_benchmark else out + _benchmark_stages(config, paths)


# ------------------------------------------------------------------ the run
class _Manifest:
    """``out/manifest.json``, kept up to date (atomically) as stages finish."""

    def __init__(self, config: PipelineConfig) -> None:
        from dsafe_agents.evaluation.shipping import code_revision

        self.path = config.out / "manifest.json"
        self.doc = json.loads(self.path.read_text()) if self.path.exists() else {"stages": {}}
        self.doc.update(command=config.command(), size=asdict(config.sizes), seed=config.seed)
        self.doc["code_revision"] = code_revision()

    def save(self) -> None:
        tmp = self.path.with_suffix(".tmp")
        tmp.write_text(json.dumps(self.doc, indent=1, default=str))
        tmp.replace(self.path)

    def run(self, stage: Stage) -> None:
        """Run ``stage`` unless its output is there, record its wall time, then its metrics."""
        if stage.done():
            print(f"[pipeline] {stage.name}: output exists, skipped")
        else:
            print(f"[pipeline] {stage.name}: dsafe {' '.join(stage.argv)}", flush=True)
            t = time.perf_counter()
            try:
                stage.make()
            except (ValueError, RuntimeError, OSError) as e:
                raise StageError(f"stage {stage.name} failed: {e}") from e
            self.doc["stages"][stage.name] = {"argv": stage.argv, "wall_s": round(time.perf_counter() - t, 1),
                                              "code_revision": self.doc["code_revision"]}
            self.save()
        stage.record(self.doc.setdefault("metrics", {}))


def run_pipeline(config: PipelineConfig) -> dict[str, Any]:
    """Run (or resume) every stage of ``config`` into ``config.out``; returns the manifest.

    Raises:
        StageError: a stage failed (the stages before it are kept and skipped by a rerun).
    """
    import torch

    from dsafe_agents.data.store import open_store

    torch.set_num_threads(config.threads)
    config.out.mkdir(parents=True, exist_ok=True)
    manifest = _Manifest(config)
    for stage in stages(config):
        manifest.run(stage)
    paths = RunPaths(config.out)
    for name, p in (("copilot", paths.copilot_data), ("eval", paths.eval_data)):
        ends = open_store(p)["meta/episode_ends"]
        manifest.doc.setdefault("data", {})[name] = {"episodes": ends.shape[0], "steps": int(ends[-1])}
    manifest.save()
    return manifest.doc
