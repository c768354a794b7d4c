"""Training loop of the baselines (:mod:`dsafe_agents.baselines`): the diffusion policies' optimiser recipe with
the baselines' own losses.

The diffusion policies' own loop (:func:`~dsafe_agents.training.loop.train_policy`: the same
:class:`~dsafe_agents.training.TrainConfig`, AdamW, cosine LR with warm-up, EMA, gradient clipping,
seed and held-out validation, which only calls ``model.loss``), run on the baseline's parameters
after the normalisation fit and the data-dependent parts (BET's k-means bins), so a baseline
trained with a given budget is comparable to a diffusion policy
trained with the same budget (Sec. IV-B: "trained on the same datasets and horizons").
"""

from __future__ import annotations

from typing import Any

import torch

from dsafe_agents.baselines.base import BaselinePolicy
from dsafe_agents.training.data import WindowTensors
from dsafe_agents.training.loop import TrainConfig, fit_stats, train_policy
from dsafe_agents.training.resume import TrainCheckpoint


def train_baseline(
    model: BaselinePolicy,
    train: WindowTensors,
    val: WindowTensors | None = None,
    config: TrainConfig | None = None,
    checkpoint: TrainCheckpoint | None = None,
) -> dict[str, Any]:
    """Train ``model`` in place (NLL for LSTM-GMM, focal + offset loss for BET); it ends on the EMA weights.

    Fits the normalisation, then the data-dependent parts (BET's k-means bins) on the training
    windows. ``checkpoint`` saves and resumes the training state (:mod:`dsafe_agents.training.resume`;
    the data-dependent parts are fitted again, the same from the same windows). Returns the history
    (``train_loss``, ``val_loss`` [(step, value)], ``wall_s``, sizes), also stored in ``model.train_info``.
    """
    cfg = config or TrainConfig()
    torch.manual_seed(cfg.seed)
    g = torch.Generator().manual_seed(cfg.seed)
    fit_stats(model, train)
    model.fit_data(train.tensors["future_action"], g)
    params = [p for n, p in model.named_parameters() if not n.startswith("encoder.")]
    return train_policy(model, train, val, cfg, fit_normalization=False, params=params, generator=g,
                        desc=f"train {model.KIND} {model.role}", checkpoint=checkpoint)
