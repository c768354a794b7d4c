"""Training loops: the diffusion policies (ε-prediction, Sec. II-G) and the visual autoencoder (MSE).

AdamW, cosine learning rate with linear warm-up, EMA weights (used for validation and saved),
a tqdm bar with the loss, validation on held-out episodes, and a seeded run (the batch order,
the diffusion steps and noise all come from one ``torch.Generator``). Under a
:class:`~dsafe_agents.training.resume.TrainCheckpoint` a loop saves its full state periodically
and continues from it (:mod:`dsafe_agents.training.resume`).
"""

from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import asdict, dataclass
from typing import Any

import numpy as np
import torch
import torch.nn.functional as F

from dsafe_agents.devices import check_device, resolve_device
from dsafe_agents.models.encoder import VisualAutoencoder, images_to_tensor
from dsafe_agents.policy import DiffusionPolicy, Normalizer
from dsafe_agents.training.data import WindowTensors
from dsafe_agents.training.resume import TrainCheckpoint, TrainingSession, config_dict, data_digest
from dsafe_agents.training.schedule import EMA, cosine_warmup_scheduler


@dataclass
class TrainConfig:
    """Optimisation settings (defaults sized for a few minutes on 2 CPU cores).

    Attributes:
        steps: optimiser steps.
        batch_size: windows (or images) per step.
        lr: peak AdamW learning rate.
        weight_decay: AdamW weight decay.
        warmup_steps: linear warm-up steps before the cosine decay.
        ema_decay: maximum EMA decay (the decay warms up from 0.1).
        val_every: steps between validation losses (0: only at the end).
        val_max: at most this many validation windows/images per evaluation.
        grad_clip: clip the gradient norm to this (0: no clipping).
        keep_best: end on the EMA weights of the lowest validation loss instead of the last step's.
            Off by default: the validation ε-loss is not plan quality (a copilot kept at its best
            validation loss had higher rollout collision / off-road rates than the last weights).
        seed: seeds the initialisation, the batch order and the diffusion noise.
        progress: show a tqdm bar.
        device: where the model trains: ``auto`` (the GPU where torch sees one, else the CPU), ``cpu``, ``cuda``
            or ``cuda:N`` (:mod:`dsafe_agents.devices`). The batches' random draws come from a CPU generator on
            every device; the trained model is saved from the CPU and loads anywhere.
    """

    steps: int = 3000
    batch_size: int = 256
    lr: float = 1e-3
    weight_decay: float = 1e-6
    warmup_steps: int = 100
    ema_decay: float = 0.999
    val_every: int = 500
    val_max: int = 4096
    grad_clip: float = 1.0
    keep_best: bool = False
    seed: int = 0
    progress: bool = True
    device: str = "auto"

    def __post_init__(self) -> None:
        check_device(self.device, "train device")
        for name in ("steps", "batch_size", "val_max"):
            if int(getattr(self, name)) != getattr(self, name) or getattr(self, name) < 1:
                raise ValueError(f"{name} must be an integer >= 1, got {getattr(self, name)!r}")
        for name in ("warmup_steps", "val_every"):
            if getattr(self, name) < 0:
                raise ValueError(f"{name} must be >= 0, got {getattr(self, name)!r}")
        if not self.lr > 0:
            raise ValueError(f"lr must be > 0, got {self.lr!r}")
        if self.weight_decay < 0 or self.grad_clip < 0:
            raise ValueError(f"weight_decay and grad_clip must be >= 0, got {self.weight_decay}, {self.grad_clip}")
        if not 0 <= self.ema_decay < 1:
            raise ValueError(f"ema_decay must be in [0, 1), got {self.ema_decay!r}")


def on_device(batch: dict[str, torch.Tensor], device: torch.device) -> dict[str, torch.Tensor]:
    """A batch dict with every tensor on ``device`` (the same tensors when they are there already)."""
    return {k: v.to(device) for k, v in batch.items()}


def _device_of(model: torch.nn.Module) -> torch.device:
    return next(model.parameters()).device


def fit_stats(policy: DiffusionPolicy, train: WindowTensors) -> Normalizer:
    """Normalisation statistics of the training windows, installed into ``policy``."""
    s, a, z = train.flat_states_actions()
    stats = Normalizer.fit(s, a, z if policy.config.use_vision else None, policy.config.latent_dim)
    policy.set_stats(stats)
    return stats


LossFn = Callable[[DiffusionPolicy, dict[str, torch.Tensor], torch.Generator], torch.Tensor]


def own_loss(policy: DiffusionPolicy, batch: dict[str, torch.Tensor], generator: torch.Generator) -> torch.Tensor:
    """The policy's own training loss (ε-prediction for the diffusion policies): :func:`train_policy`'s default."""
    return policy.loss(batch, generator)


@torch.no_grad()
def policy_val_loss(
    policy: DiffusionPolicy, data: WindowTensors, max_windows: int = 4096, seed: int = 1234, batch_size: int = 1024,
    *, loss: LossFn = own_loss,
) -> float:
    """Mean loss over (up to ``max_windows``, evenly spaced) windows with fixed noise: comparable across calls."""
    n = len(data)
    idx = torch.linspace(0, n - 1, min(n, max_windows)).round().long().unique()
    g = torch.Generator().manual_seed(seed)
    total = 0.0
    for i in range(0, len(idx), batch_size):
        sel = idx[i : i + batch_size]
        total += float(loss(policy, on_device(data.batch(sel), _device_of(policy)), g)) * len(sel)
    return total / len(idx)


def _model_params(policy: DiffusionPolicy) -> list[torch.nn.Parameter]:
    return list(policy.obs_encoder.parameters()) + list(policy.unet.parameters())


@dataclass
class _LoopVars:
    """What a training loop accumulates across steps (saved with its state for a resume)."""

    hist: dict[str, Any]
    run: float = 0.0  # sum of the losses since the last logged interval
    cnt: int = 0
    best: list[Any] | None = None  # keep_best: [val loss, step, EMA parameters]
    wall_s: float = 0.0  # loop time of the earlier runs of a resumed training

    def state(self, t0: float) -> dict[str, Any]:
        return {**asdict(self), "wall_s": self.wall_s + time.perf_counter() - t0}

    def add_loss(self, step: int, loss: float, *, log_every: int, last_step: int) -> float | None:
        """Add one step's training loss; at the end of a logged interval, record and return its mean."""
        self.run += loss
        self.cnt += 1
        if self.cnt != log_every and step != last_step:
            return None
        mean = self.run / self.cnt
        self.hist["train_loss"].append((step + 1, mean))
        self.run, self.cnt = 0.0, 0
        return mean


def _train_identity(cfg: TrainConfig, model: torch.nn.Module, checkpoint: TrainCheckpoint | None,
                    **data: str) -> dict[str, Any]:
    """What a resumed training state must match: the loop's settings (not the bar), the model, the data."""
    if checkpoint is None:
        return {}
    settings = {k: v for k, v in asdict(cfg).items() if k not in ("progress", "device")}  # a run may resume elsewhere
    return {"config": settings, "model": config_dict(model), "kind": getattr(model, "KIND", type(model).__name__),
            **data, "run": checkpoint.run}


def train_policy(
    policy: DiffusionPolicy,
    train: WindowTensors,
    val: WindowTensors | None = None,
    config: TrainConfig | None = None,
    *,
    fit_normalization: bool = True,
    params: list[torch.nn.Parameter] | None = None,
    generator: torch.Generator | None = None,
    desc: str | None = None,
    checkpoint: TrainCheckpoint | None = None,
    loss: LossFn = own_loss,
) -> dict[str, Any]:
    """Train ``policy`` in place on its own ``loss`` (ε-prediction for the diffusion policies); it ends
    on the EMA weights.

    ``params`` are the trained parameters (default: the observation encoder and the U-Net),
    ``generator`` the batch sampler's generator (default: seeded with ``config.seed``), ``desc``
    the progress bar's label; the baselines pass their own (:mod:`dsafe_agents.training.baselines`). ``loss``
    is the training and validation loss (default the policy's own; the few-step students pass
    :func:`~dsafe_agents.training.distill.distillation_loss`).
    ``checkpoint`` saves the full training state periodically and continues from a saved one
    (:mod:`dsafe_agents.training.resume`): a resumed run ends on the same weights.

    Returns the history: ``train_loss`` [(step, loss)] averaged per logging interval,
    ``val_loss`` [(step, loss)] of the EMA weights, ``best_step`` / ``best_val_loss`` (the
    weights kept with ``keep_best``), ``wall_s``, ``resumed_at`` (the steps a resumed run
    continued after) and sizes; also stored in ``policy.train_info``.

    Raises:
        TrainingInterrupted: a SIGINT / SIGTERM under a ``checkpoint``, after the state was saved.
        ValueError: a saved state of another run (naming the field that differs).
    """
    cfg = config or TrainConfig()
    torch.manual_seed(cfg.seed)
    g = generator if generator is not None else torch.Generator().manual_seed(cfg.seed)
    if fit_normalization:
        fit_stats(policy, train)
    device = resolve_device(cfg.device, "train device")
    policy.to(device)  # before the optimiser and the EMA copy are made
    params = _model_params(policy) if params is None else params
    opt = torch.optim.AdamW(params, lr=cfg.lr, weight_decay=cfg.weight_decay)
    sched = cosine_warmup_scheduler(opt, cfg.warmup_steps, cfg.steps)
    ema = EMA(policy, cfg.ema_decay)
    identity = _train_identity(cfg, policy, checkpoint, train_data=train.digest() if checkpoint else "",
                               val_data=val.digest() if checkpoint and val is not None else "")
    session = TrainingSession(checkpoint, cfg.steps, policy, ema, opt, sched, g, identity)
    start, saved = session.restore()
    lv = _LoopVars(hist={"train_loss": [], "val_loss": []}) if saved is None else _LoopVars(**saved)
    if start:
        lv.hist.setdefault("resumed_at", []).append(start)
    from tqdm import tqdm

    n = len(train)
    bs = min(cfg.batch_size, n)
    t0 = time.perf_counter()
    log_every = max(1, min(100, cfg.steps // 20))
    policy.train()
    bar = tqdm(range(start, cfg.steps), initial=start, total=cfg.steps, desc=desc or f"train {policy.KIND}",
               disable=not cfg.progress, mininterval=0.5)
    with session.steps(lambda: lv.state(t0)) as done:
        for step in bar:
            idx = torch.randint(0, n, (bs,), generator=g)
            value = loss(policy, on_device(train.batch(idx), device), g)
            if not torch.isfinite(value):
                raise FloatingPointError(f"non-finite training loss at step {step}: {float(value)}")
            opt.zero_grad(set_to_none=True)
            value.backward()
            if cfg.grad_clip > 0:
                torch.nn.utils.clip_grad_norm_(params, cfg.grad_clip)
            opt.step()
            sched.step()
            ema.update(policy)
            mean = lv.add_loss(step, value.item(), log_every=log_every, last_step=cfg.steps - 1)
            if mean is not None:
                bar.set_postfix(loss=f"{mean:.4f}", lr=f"{sched.get_last_lr()[0]:.1e}")
            _validate_policy(cfg, step, ema, val, lv, bar, loss)
            done(step)
    return _finish_policy(policy, ema, train, val, cfg, lv, t0)


def _validate_policy(cfg: TrainConfig, step: int, ema: EMA, val: WindowTensors | None, lv: _LoopVars, bar,
                     loss: LossFn) -> None:
    """The EMA weights' validation loss after ``step`` when due; keeps the best weights with ``keep_best``."""
    last = step == cfg.steps - 1
    if val is not None and len(val) and (last or (cfg.val_every and (step + 1) % cfg.val_every == 0)):
        ema.model.eval()
        vl = policy_val_loss(ema.model, val, cfg.val_max, loss=loss)
        lv.hist["val_loss"].append((step + 1, vl))
        bar.write(f"step {step + 1}: val loss (EMA) {vl:.4f}")
        if cfg.keep_best and (lv.best is None or vl < lv.best[0]):
            lv.best = [vl, step + 1, [p.detach().clone() for p in ema.model.parameters()]]


def _finish_policy(policy: DiffusionPolicy, ema: EMA, train: WindowTensors, val: WindowTensors | None,
                   cfg: TrainConfig, lv: _LoopVars, t0: float) -> dict[str, Any]:
    """End on the EMA (or best EMA) weights and complete the history."""
    hist = lv.hist
    if lv.best is not None:
        with torch.no_grad():
            for pe, pb in zip(ema.model.parameters(), lv.best[2], strict=True):
                pe.copy_(pb)
        hist.update(best_val_loss=lv.best[0], best_step=lv.best[1])
    ema.copy_to(policy)
    policy.eval()
    hist.update(
        wall_s=lv.wall_s + time.perf_counter() - t0,
        train_windows=len(train),
        val_windows=0 if val is None else len(val),
        train_episodes=int(train.episode.unique().numel()),
        val_episodes=0 if val is None else int(val.episode.unique().numel()),
        train_config=asdict(cfg),
    )
    policy.train_info.update(hist)
    return hist


def obstacle_mask(x: torch.Tensor) -> torch.Tensor:
    """Pixels of the obstacles' red (``(B, 3, H, W)`` in [0, 1] → ``(B, 1, H, W)`` bool).

    Red dominates green and blue by 0.3 only on obstacles (road, grass and the blue car are not).
    """
    return ((x[:, 0] - torch.maximum(x[:, 1], x[:, 2])) > 0.3).unsqueeze(1)


def weighted_mse(rec: torch.Tensor, x: torch.Tensor, obstacle_weight: float = 1.0) -> torch.Tensor:
    """MSE with obstacle pixels weighted ``obstacle_weight`` times (1: the plain MSE of Sec. II-G).

    Obstacles cover well under 1% of a patch, so under the plain MSE the 128-d bottleneck drops
    them; weighting their pixels keeps them in z, which the copilot needs to plan around them.
    """
    se = (rec - x) ** 2
    if obstacle_weight == 1.0:
        return se.mean()
    w = 1.0 + (obstacle_weight - 1.0) * obstacle_mask(x).float()
    return (se * w).mean()


@torch.no_grad()
def reconstruction_errors(model: VisualAutoencoder, images: Any, batch_size: int = 256,
                          max_images: int = 4096) -> dict[str, float]:
    """``mse`` over all pixels (in [0, 1]) and ``obstacle_mse`` over obstacle pixels only, on up to
    ``max_images`` evenly spaced images."""
    n = images.shape[0]
    idx = np.unique(np.linspace(0, n - 1, min(n, max_images)).round().astype(int))
    model.eval()
    total, ob_se, ob_n = 0.0, 0.0, 0.0
    for i in range(0, len(idx), batch_size):
        x = images_to_tensor(np.asarray(images[idx[i : i + batch_size]])).to(_device_of(model))
        rec = model(x)
        total += float(F.mse_loss(rec, x, reduction="sum")) / x[0].numel()
        m = obstacle_mask(x)
        ob_se += float((((rec - x) ** 2) * m).sum())
        ob_n += float(m.sum()) * 3
    return {"mse": total / len(idx), "obstacle_mse": ob_se / ob_n if ob_n else float("nan")}


def reconstruction_mse(model: VisualAutoencoder, images: Any, batch_size: int = 256, max_images: int = 4096) -> float:
    """Mean squared reconstruction error (pixels in [0, 1]) over up to ``max_images`` evenly spaced images."""
    return reconstruction_errors(model, images, batch_size, max_images)["mse"]


def train_encoder(
    model: VisualAutoencoder,
    images: np.ndarray,
    val_images: np.ndarray | None = None,
    config: TrainConfig | None = None,
    obstacle_weight: float = 1.0,
    checkpoint: TrainCheckpoint | None = None,
) -> dict[str, Any]:
    """Train the autoencoder in place on uint8 images ``(N, 96, 96, 3)`` with MSE; ends on the EMA weights.

    ``obstacle_weight`` > 1 weights obstacle pixels in the MSE (:func:`weighted_mse`);
    ``checkpoint`` as in :func:`train_policy`.
    """
    if not obstacle_weight >= 1.0:
        raise ValueError(f"obstacle_weight must be >= 1, got {obstacle_weight!r}")
    cfg = config or TrainConfig(steps=1500, batch_size=64, lr=1e-3, val_every=500)
    torch.manual_seed(cfg.seed)
    g = torch.Generator().manual_seed(cfg.seed)
    device = resolve_device(cfg.device, "train device")
    model.to(device)
    opt = torch.optim.AdamW(model.parameters(), lr=cfg.lr, weight_decay=cfg.weight_decay)
    sched = cosine_warmup_scheduler(opt, cfg.warmup_steps, cfg.steps)
    ema = EMA(model, cfg.ema_decay)
    identity = _train_identity(cfg, model, checkpoint, obstacle_weight=obstacle_weight,
                               train_data=data_digest(images) if checkpoint else "",
                               val_data=data_digest(val_images) if checkpoint else "")
    session = TrainingSession(checkpoint, cfg.steps, model, ema, opt, sched, g, identity)
    start, saved = session.restore()
    lv = _LoopVars(hist={"train_loss": [], "val_mse": []}) if saved is None else _LoopVars(**saved)
    if start:
        lv.hist.setdefault("resumed_at", []).append(start)
    from tqdm import tqdm

    n = images.shape[0]
    bs = min(cfg.batch_size, n)
    t0 = time.perf_counter()
    log_every = max(1, min(100, cfg.steps // 20))
    model.train()
    bar = tqdm(range(start, cfg.steps), initial=start, total=cfg.steps, desc="train encoder",
               disable=not cfg.progress, mininterval=0.5)
    with session.steps(lambda: lv.state(t0)) as done:
        for step in bar:
            idx = torch.randint(0, n, (bs,), generator=g).numpy()
            x = images_to_tensor(images[np.sort(idx)]).to(device)
            loss = weighted_mse(model(x), x, obstacle_weight)
            opt.zero_grad(set_to_none=True)
            loss.backward()
            opt.step()
            sched.step()
            ema.update(model)
            mean = lv.add_loss(step, loss.item(), log_every=log_every, last_step=cfg.steps - 1)
            if mean is not None:
                bar.set_postfix(mse=f"{mean:.5f}")
            last = step == cfg.steps - 1
            if val_images is not None and len(val_images) and (last or (cfg.val_every and
                                                                        (step + 1) % cfg.val_every == 0)):
                vm = reconstruction_mse(ema.model, val_images, max_images=cfg.val_max)
                lv.hist["val_mse"].append((step + 1, vm))
                bar.write(f"step {step + 1}: held-out reconstruction MSE (EMA) {vm:.5f}")
            done(step)
    ema.copy_to(model)
    model.eval()
    hist = lv.hist
    hist.update(
        wall_s=lv.wall_s + time.perf_counter() - t0,
        train_images=n,
        obstacle_weight=obstacle_weight,
        val_images=0 if val_images is None else len(val_images),
        train_config=asdict(cfg),
    )
    return hist
