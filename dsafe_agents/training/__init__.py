"""Training of the visual encoder, the two diffusion policies and the baselines (resumable, :mod:`.resume`)."""

from dsafe_agents.training.baselines import train_baseline
from dsafe_agents.training.data import WindowTensors, cached_latents, encode_images
from dsafe_agents.training.loop import (
    TrainConfig,
    fit_stats,
    policy_val_loss,
    reconstruction_mse,
    train_encoder,
    train_policy,
)
from dsafe_agents.training.resume import TrainCheckpoint, TrainingInterrupted
from dsafe_agents.training.schedule import EMA, cosine_warmup_factor, cosine_warmup_scheduler

__all__ = [
    "EMA",
    "TrainCheckpoint",
    "TrainConfig",
    "TrainingInterrupted",
    "WindowTensors",
    "cached_latents",
    "cosine_warmup_factor",
    "cosine_warmup_scheduler",
    "encode_images",
    "fit_stats",
    "policy_val_loss",
    "reconstruction_mse",
    "train_baseline",
    "train_encoder",
    "train_policy",
]
