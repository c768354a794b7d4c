"""Training runs from demonstration stores to a run folder: the visual encoder and the two policies (Sec. II-C, II-G).

A job is a frozen settings object; :func:`train_encoder_job` and :func:`train_policy_job` run it and write
into ``job.out``:

* the encoder: ``encoder.pt``, ``reconstructions.png``, ``loss.png``, ``metrics.json``;
* a policy (diffusion or a Sec. IV-B baseline): ``evaluator.pt`` / ``copilot.pt`` (EMA weights, config,
  normalisation, the embedded encoder), ``loss.png``, ``metrics.json``.

Both resume: every ``checkpoint_every`` steps, and at an interrupt (Ctrl-C, SIGTERM), the full training
state goes to ``out/train_state.pt`` (atomic), and the same job run again continues from it, ending on the
same weights as a run never stopped. A state of another run (data, model or optimisation) is refused
naming the field (:class:`~dsafe_agents.training.resume.ResumeError`); ``restart`` starts over. The state
file is removed once the final checkpoint is written. ``dsafe train`` is the command line of these jobs.
"""

from __future__ import annotations

import json
import os
import tempfile
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from dsafe_agents.training.loop import TrainConfig
from dsafe_agents.training.resume import DEFAULT_EVERY, TRAIN_STATE_FILE, TrainCheckpoint

# the optimisation each job trains with unless told otherwise (the shipped models' settings)
ENCODER_TRAINING: dict[str, Any] = {"steps": 1500, "batch_size": 64, "lr": 1e-3}
POLICY_TRAINING: dict[str, Any] = {"steps": 3000, "batch_size": 256, "lr": 3e-3}
STUDENT_TRAINING: dict[str, Any] = {"steps": 3000, "batch_size": 256, "lr": 1e-3}
IMAGE_SHAPE = (96, 96, 3)  # the env's observation image
MIN_VAL_IMAGES = 256  # held-out images of the encoder: a tenth of max_images, at least this many
ROW_SLAB = 4096  # store rows read at once when gathering images
BACKBONES = ("diffusion", "lstm_gmm", "bet")


def write_json(obj: Any, path: Path) -> Path:
    """Write ``obj`` as indented JSON atomically (numpy values as lists), as an ordinary 0644 file."""
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=".tmp")
    with os.fdopen(fd, "w") as f:
        json.dump(obj, f, indent=2, default=lambda o: o.tolist() if hasattr(o, "tolist") else str(o))
    os.chmod(tmp, 0o644)  # mkstemp creates 0600
    os.replace(tmp, path)
    return path


def _int_at_least(name: str, value: Any, low: int) -> None:
    if isinstance(value, bool) or not isinstance(value, int) or value < low:
        raise ValueError(f"{name} must be an integer >= {low}, got {value!r}")


@dataclass(frozen=True, kw_only=True)
class TrainingJob:
    """What every training job shares: its run folder, optimisation, split and resumption.

    Attributes:
        out: run folder (created).
        train: the optimisation (steps, batch size, learning rate, warm-up, validation period, seed of the
            split, the initialisation and the noise, progress bar, keep-best).
        val_fraction: fraction of each store's episodes held out, in [0, 1).
        checkpoint_every: steps between saves of the training state into ``out/train_state.pt`` (0: only at an
            interrupt and after the last step).
        resume: require a saved training state to continue (without it or ``restart``, a saved state is
            continued if there is one).
        restart: start over, replacing a saved training state.
    """

    out: Path
    train: TrainConfig
    val_fraction: float = 0.1
    checkpoint_every: int = DEFAULT_EVERY
    resume: bool = False
    restart: bool = False

    def __post_init__(self) -> None:
        object.__setattr__(self, "out", Path(self.out))
        if not 0 <= self.val_fraction < 1:
            raise ValueError(f"val_fraction must be in [0, 1), got {self.val_fraction!r}")
        _int_at_least("checkpoint_every", self.checkpoint_every, 0)
        if self.resume and self.restart:
            raise ValueError("resume and restart exclude each other")

    @property
    def state_path(self) -> Path:
        """The saved training state of the run."""
        return self.out / TRAIN_STATE_FILE

    def check_state(self) -> None:
        """Raise ValueError when ``resume`` is set and there is no saved training state (before any work)."""
        if self.resume and not self.state_path.is_file():
            raise ValueError(f"resume: no saved training state {self.state_path}")

    def checkpoint(self, run: dict[str, Any]) -> TrainCheckpoint:
        """The training state's place, with ``run`` (the job's own part of the run's identity)."""
        return TrainCheckpoint(self.state_path, every=self.checkpoint_every, run=run, resume=not self.restart)


@dataclass(frozen=True, kw_only=True)
class EncoderJob(TrainingJob):
    """The visual autoencoder (MSE reconstruction) on images of one or more stores.

    Attributes:
        data: demonstration stores; each one's episodes are split by ``val_fraction``.
        max_images: training images (evenly spaced rows of the training episodes, shared out by store size).
        latent_dim: size of z.
        obstacle_weight: weight of obstacle pixels in the MSE (>= 1; 1: plain MSE); keeps small obstacles in z.
    """

    data: tuple[Path, ...]
    train: TrainConfig = field(default_factory=lambda: TrainConfig(**ENCODER_TRAINING))
    max_images: int = 20000
    latent_dim: int = 128
    obstacle_weight: float = 30.0

    def __post_init__(self) -> None:
        super().__post_init__()
        object.__setattr__(self, "data", tuple(Path(p) for p in self.data))
        if not self.data:
            raise ValueError("at least one store is needed")
        _int_at_least("max_images", self.max_images, 1)
        _int_at_least("latent_dim", self.latent_dim, 1)
        if not self.obstacle_weight >= 1.0:
            raise ValueError(f"obstacle_weight must be >= 1, got {self.obstacle_weight!r}")


@dataclass(frozen=True, kw_only=True)
class PolicyJob(TrainingJob):
    """The evaluator or the copilot (the diffusion policy, or a Sec. IV-B baseline in the same role).

    Attributes:
        role: ``"evaluator"`` or ``"copilot"``.
        data: the demonstration store.
        encoder: ``encoder.pt`` of an :class:`EncoderJob` (needed unless ``use_vision`` is False).
        t_obs / t_pred: observation window and plan horizon (None: the role's, 20/30 and 10/15).
        use_position / use_vision: ablation switches (drop the position p from the state / the latent z).
        use_action_history: condition on past human actions (None: the role's; the copilot never does).
        obs_step_dim: the observation encoder's per-step layer width, 0 for none (None: the role's).
        channels: U-Net channels per level (diffusion).
        backbone: ``"diffusion"``, ``"lstm_gmm"`` or ``"bet"``.
        num_modes / num_bins: LSTM-GMM mixture components / BET k-means action bins.
        latent_cache: folder for the store's precomputed latents (shared between jobs).
    """

    role: str
    data: Path
    train: TrainConfig = field(default_factory=lambda: TrainConfig(**POLICY_TRAINING))
    encoder: Path | None = None
    t_obs: int | None = None
    t_pred: int | None = None
    use_position: bool = True
    use_vision: bool = True
    use_action_history: bool | None = None
    obs_step_dim: int | None = None
    channels: tuple[int, ...] = (32, 64)
    backbone: str = "diffusion"
    num_modes: int = 5
    num_bins: int = 16
    latent_cache: Path = Path("runs/latent_cache")

    def __post_init__(self) -> None:
        super().__post_init__()
        if self.role not in _roles():
            raise ValueError(f"role must be one of {sorted(_roles())}, got {self.role!r}")
        if self.backbone not in BACKBONES:
            raise ValueError(f"backbone must be one of {BACKBONES}, got {self.backbone!r}")
        if self.use_vision and self.encoder is None:
            raise ValueError("an encoder checkpoint is required unless use_vision is False")
        object.__setattr__(self, "data", Path(self.data))
        object.__setattr__(self, "latent_cache", Path(self.latent_cache))
        object.__setattr__(self, "channels", tuple(self.channels))

    @property
    def checkpoint_path(self) -> Path:
        """The trained policy: ``out/<role>.pt``."""
        return self.out / f"{self.role}.pt"


def _roles() -> dict[str, tuple[Any, Any]]:
    """Role name -> (policy class, config class)."""
    from dsafe_agents.copilot import Copilot, CopilotConfig
    from dsafe_agents.evaluator import Evaluator, EvaluatorConfig

    return {"evaluator": (Evaluator, EvaluatorConfig), "copilot": (Copilot, CopilotConfig)}


# ------------------------------------------------------------------ encoder
def _read_rows(arr: Any, rows: Any, slab: int = ROW_SLAB) -> Any:
    """``arr[rows]`` for sorted rows of a Zarr array, read slab by slab (one pass, bounded memory)."""
    import numpy as np

    out = []
    for s in range(0, int(rows[-1]) + 1, slab):
        m = rows[(rows >= s) & (rows < s + slab)]
        if len(m):
            out.append(np.asarray(arr[s : int(m[-1]) + 1])[m - s])
    return np.concatenate(out)


def _encoder_images(job: EncoderJob) -> tuple[Any, Any, int]:
    """Training and held-out images of the job's stores, and the held-out episodes' row count."""
    import numpy as np

    from dsafe_agents.data.store import episode_ranges, open_store
    from dsafe_agents.data.windows import split_episodes

    roots, tr_rows, va_rows = [], [], []
    for path in job.data:
        root = open_store(path)
        rng = episode_ranges(root)
        if len(rng) == 0:
            raise ValueError(f"{path}: the store has no episodes")
        tr, va = split_episodes(len(rng), job.val_fraction, job.train.seed)
        roots.append(root)
        tr_rows.append(np.concatenate([np.arange(*rng[e]) for e in tr]))
        va_rows.append(np.concatenate([np.arange(*rng[e]) for e in va]) if va else np.zeros(0, int))

    def gather(rows_per_store: list[Any], limit: int) -> Any:
        total = sum(len(r) for r in rows_per_store)
        out = []
        for root, rows in zip(roots, rows_per_store, strict=True):
            k = min(len(rows), max(1, round(limit * len(rows) / max(total, 1)))) if len(rows) else 0
            if k:
                picked = rows[np.unique(np.linspace(0, len(rows) - 1, k).round()).astype(int)]
                out.append(_read_rows(root["data/image"], picked))
        return np.concatenate(out) if out else np.zeros((0, *IMAGE_SHAPE), np.uint8)

    print("loading images ...", flush=True)
    train = gather(tr_rows, job.max_images)
    val = gather(va_rows, max(job.max_images // 10, MIN_VAL_IMAGES))
    return train, val, sum(len(r) for r in va_rows)


def train_encoder_job(job: EncoderJob) -> dict[str, Any]:
    """Train the visual autoencoder of ``job`` and write its run folder; returns ``metrics.json``'s content.

    Raises:
        ValueError: a store without episodes; ``ResumeError`` (a ValueError) for a saved state of another run.
        TrainingInterrupted: a signal stopped the run after saving its state.
    """
    import torch

    from dsafe_agents.models import EncoderConfig, VisualAutoencoder
    from dsafe_agents.training.figures import loss_plot, reconstruction_figure
    from dsafe_agents.training.loop import reconstruction_errors, train_encoder

    job.check_state()
    ck = job.checkpoint({"data": [str(p.resolve()) for p in job.data], "max_images": job.max_images,
                         "val_fraction": job.val_fraction})
    train_imgs, val_imgs, val_rows = _encoder_images(job)
    print(f"{len(train_imgs)} training images, {len(val_imgs)} held-out images "
          f"({val_rows} rows of held-out episodes)")
    torch.manual_seed(job.train.seed)
    model = VisualAutoencoder(EncoderConfig(latent_dim=job.latent_dim))
    has_val = len(val_imgs) > 0
    hist = train_encoder(model, train_imgs, val_imgs if has_val else None, job.train, job.obstacle_weight,
                         checkpoint=ck)
    errs = reconstruction_errors(model, val_imgs) if has_val else {"mse": float("nan"), "obstacle_mse": float("nan")}
    job.out.mkdir(parents=True, exist_ok=True)
    info = {"data": [str(p) for p in job.data], **hist, "val_mse_history": hist["val_mse"], "val_mse": errs["mse"],
            "val_obstacle_mse": errs["obstacle_mse"]}
    model.save(job.out / "encoder.pt", {k: v for k, v in info.items() if k != "train_loss"})
    reconstruction_figure(model, val_imgs if has_val else train_imgs, job.out / "reconstructions.png", errs["mse"])
    loss_plot({"train_loss": hist["train_loss"], "val_loss": hist["val_mse"]}, job.out / "loss.png",
              "visual autoencoder (MSE)")
    write_json(info, job.out / "metrics.json")
    ck.discard()
    return info


# ------------------------------------------------------------------ policies
def _policy_config(job: PolicyJob, encoder: Any) -> Any:
    """The diffusion policy config of the job's role, windows and switches."""
    from dsafe_agents.diffusion import UNetConfig

    _, ccls = _roles()[job.role]
    given = {"t_obs": job.t_obs, "t_pred": job.t_pred, "use_action_history": job.use_action_history,
             "obs_step_dim": job.obs_step_dim}
    return ccls(use_position=job.use_position, use_vision=job.use_vision,
                latent_dim=encoder.config.latent_dim if encoder else 128, unet=UNetConfig(channels=job.channels),
                **{k: v for k, v in given.items() if v is not None})


def _untrained_policy(job: PolicyJob, pcfg: Any, encoder: Any) -> tuple[Any, Any]:
    """The policy to train and its training function (the diffusion loop, or the baselines')."""
    from dsafe_agents.training.loop import train_policy

    if job.backbone == "diffusion":
        return _roles()[job.role][0](pcfg, encoder=encoder), train_policy
    from dsafe_agents.baselines import baseline_from_policy_config
    from dsafe_agents.training.baselines import train_baseline

    return baseline_from_policy_config(job.backbone, job.role, pcfg, encoder, job), train_baseline


def train_policy_job(job: PolicyJob) -> dict[str, Any]:
    """Train the evaluator or copilot of ``job`` and write its run folder; returns ``metrics.json``'s content.

    The store's visual latents are computed once per encoder and cached under ``job.latent_cache``.

    Raises:
        ValueError: a bad model setting, a store without episodes; ``ResumeError`` (a ValueError) for a saved
            state of another run.
        TrainingInterrupted: a signal stopped the run after saving its state.
    """
    import torch

    from dsafe_agents.data.store import episode_ranges, open_store
    from dsafe_agents.data.windows import WindowDataset, split_episodes
    from dsafe_agents.models import VisualAutoencoder
    from dsafe_agents.training.data import WindowTensors, store_latents
    from dsafe_agents.training.figures import loss_plot

    job.check_state()
    encoder = VisualAutoencoder.load(job.encoder) if job.use_vision else None
    pcfg = _policy_config(job, encoder)
    root = open_store(job.data)
    n_ep = len(episode_ranges(root))
    if n_ep == 0:
        raise ValueError(f"{job.data}: the store has no episodes")
    train_eps, val_eps = split_episodes(n_ep, job.val_fraction, job.train.seed)
    prog = job.train.progress
    latents = store_latents(encoder, root, job.data, job.latent_cache, prog) if job.use_vision else None
    train = WindowTensors.from_items(WindowDataset(root, pcfg.t_obs, pcfg.t_pred, train_eps, latents), prog, "train")
    val = WindowTensors.from_items(WindowDataset(root, pcfg.t_obs, pcfg.t_pred, val_eps, latents), prog, "val") \
        if val_eps else None
    print(f"{job.role}: {len(train)} training windows from {len(train_eps)} episodes, "
          f"{0 if val is None else len(val)} validation windows from {len(val_eps)} episodes")
    ck = job.checkpoint({"data": str(job.data.resolve()), "backbone": job.backbone,
                         "encoder": None if encoder is None else encoder.fingerprint(),
                         "val_fraction": job.val_fraction, "train_episodes": train_eps, "val_episodes": val_eps})
    torch.manual_seed(job.train.seed)
    policy, fit = _untrained_policy(job, pcfg, encoder)
    hist = fit(policy, train, val, job.train, checkpoint=ck)
    policy.train_info.update(data=str(job.data), train_episodes=train_eps, val_episodes=val_eps,
                             encoder=None if job.encoder is None else str(job.encoder), seed=job.train.seed)
    job.out.mkdir(parents=True, exist_ok=True)
    policy.save(job.checkpoint_path)
    loss_name = "ε-prediction loss" if job.backbone == "diffusion" else f"{policy.KIND} loss"
    loss_plot(hist, job.out / "loss.png", f"{job.role} {loss_name}")
    metrics = {"config": policy.config.to_dict(), **policy.train_info}
    write_json(metrics, job.out / "metrics.json")
    ck.discard()
    return metrics


# ------------------------------------------------------------------ students
@dataclass(frozen=True, kw_only=True)
class StudentJob(TrainingJob):
    """A few-step student of a trained diffusion evaluator or copilot (:mod:`dsafe_agents.training.distill`).

    Attributes:
        teacher: the teacher's checkpoint.
        data: the demonstration store whose windows the student learns on (the teacher's own).
        student_steps: DDIM jumps of the student's chain, 1..1000.
        teacher_steps: steps of the teacher's DDIM chain that the student learns to land on (the shipped
            ``sampler.steps``); each student step must be one of its steps.
        draws: noise draws (teacher chains) per training window, >= 1.
        latent_cache: folder for the store's precomputed latents (shared with the training jobs).
    """

    teacher: Path
    data: Path
    train: TrainConfig = field(default_factory=lambda: TrainConfig(**STUDENT_TRAINING))
    student_steps: int = 2
    teacher_steps: int = 10
    draws: int = 2
    latent_cache: Path = Path("runs/latent_cache")

    def __post_init__(self) -> None:
        super().__post_init__()
        for name in ("student_steps", "teacher_steps", "draws"):
            _int_at_least(name, getattr(self, name), 1)
        for name in ("teacher", "data", "latent_cache"):
            object.__setattr__(self, name, Path(getattr(self, name)))

    @property
    def checkpoint_path(self) -> Path:
        """The trained student: ``out/student.pt``."""
        return self.out / "student.pt"


def _load_teacher(job: StudentJob) -> Any:
    from dsafe_agents.loading import load_policy
    from dsafe_agents.policy import DiffusionPolicy
    from dsafe_agents.training.distill import student_schedule

    teacher = load_policy(job.teacher)
    if not isinstance(teacher, DiffusionPolicy):
        raise ValueError(f"{job.teacher}: a {teacher.KIND} baseline has no diffusion chain to distil")
    if teacher.config.distilled_steps is not None:
        raise ValueError(f"{job.teacher}: is already a {teacher.config.distilled_steps}-step student")
    student_schedule(teacher.schedule.K, job.student_steps, job.teacher_steps)
    return teacher


def distill_student_job(job: StudentJob) -> dict[str, Any]:
    """Distil the student of ``job`` and write ``student.pt``, ``loss.png`` and ``metrics.json`` into ``job.out``.

    Raises:
        ValueError: a teacher that cannot be distilled, a store without episodes; ``ResumeError`` for a saved
            state of another run.
        TrainingInterrupted: a signal stopped the run after saving its state.
    """
    from dsafe_agents.data.store import episode_ranges, open_store
    from dsafe_agents.data.windows import WindowDataset, split_episodes
    from dsafe_agents.training.data import WindowTensors, file_key, store_latents
    from dsafe_agents.training.distill import distillation_loss, make_student, student_gap, teacher_paths
    from dsafe_agents.training.figures import loss_plot
    from dsafe_agents.training.loop import train_policy

    job.check_state()
    teacher = _load_teacher(job)
    cfg, prog = teacher.config, job.train.progress
    root = open_store(job.data)
    n_ep = len(episode_ranges(root))
    if n_ep == 0:
        raise ValueError(f"{job.data}: the store has no episodes")
    train_eps, val_eps = split_episodes(n_ep, job.val_fraction, job.train.seed)
    latents = store_latents(teacher.encoder, root, job.data, job.latent_cache, prog) if cfg.use_vision else None
    windows = {name: WindowTensors.from_items(WindowDataset(root, cfg.t_obs, cfg.t_pred, eps, latents), prog, name)
               for name, eps in (("train", train_eps), ("val", val_eps)) if eps}
    paths = {name: teacher_paths(teacher, w, student_steps=job.student_steps, teacher_steps=job.teacher_steps,
                                 draws=job.draws, seed=job.train.seed + i, progress=prog)
             for i, (name, w) in enumerate(windows.items())}
    print(f"student of {job.teacher}: {len(paths['train'])} teacher chains of {job.teacher_steps} steps from "
          f"{len(train_eps)} episodes ({job.draws} per window), {len(paths.get('val', ()))} held out")
    ck = job.checkpoint({"teacher": file_key(job.teacher), "data": str(job.data.resolve()),
                         "student_steps": job.student_steps, "teacher_steps": job.teacher_steps,
                         "draws": job.draws, "val_fraction": job.val_fraction})
    student = make_student(teacher, job.student_steps)
    hist = train_policy(student, paths["train"], paths.get("val"), job.train, fit_normalization=False,
                        loss=distillation_loss, desc=f"distil a {job.student_steps}-step student", checkpoint=ck)
    gap = student_gap(student, teacher, windows.get("val", windows["train"]), teacher_steps=job.teacher_steps,
                      seed=job.train.seed)
    student.train_info.update(teacher=str(job.teacher), data=str(job.data), teacher_steps=job.teacher_steps,
                              student_steps=job.student_steps, draws=job.draws, seed=job.train.seed, gap=gap)
    job.out.mkdir(parents=True, exist_ok=True)
    student.save(job.checkpoint_path)
    loss_plot(hist, job.out / "loss.png", f"{job.student_steps}-step student of the {teacher.KIND} (plan MSE)")
    metrics = {"config": student.config.to_dict(), **student.train_info}
    write_json(metrics, job.out / "metrics.json")
    ck.discard()
    return metrics
