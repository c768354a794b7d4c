"""Training loop of the baselines: the diffusion policies' optimiser recipe with the baselines' own losses.

Same :class:`~dsafe_agents.training.TrainConfig` (steps, batch, AdamW, cosine LR with warm-up,
EMA, gradient clipping, seed), the same normalisation fit (:func:`~dsafe_agents.training.fit_stats`)
and the same held-out validation (:func:`~dsafe_agents.training.policy_val_loss`, which only calls
``model.loss``), so a baseline trained with a given budget is comparable to a diffusion policy
trained with the same budget (Sec. IV-B: "trained on the same datasets and horizons").
"""

from __future__ import annotations

import time
from dataclasses import asdict
from typing import Any

import torch

from dsafe_agents.baselines.base import BaselinePolicy
from dsafe_agents.training import EMA, TrainConfig, WindowTensors, cosine_warmup_scheduler, fit_stats, policy_val_loss


def train_baseline(
    model: BaselinePolicy,
    train: WindowTensors,
    val: WindowTensors | None = None,
    config: TrainConfig | None = None,
) -> dict[str, Any]:
    """Train ``model`` in place (NLL for LSTM-GMM, focal + offset loss for BET); it ends on the EMA weights.

    Fits the normalisation, then the data-dependent parts (BET's k-means bins) on the training
    windows. Returns the history (``train_loss``, ``val_loss`` [(step, value)], ``wall_s``, sizes),
    also stored in ``model.train_info``.
    """
    from tqdm import tqdm

    cfg = config or TrainConfig()
    torch.manual_seed(cfg.seed)
    g = torch.Generator().manual_seed(cfg.seed)
    fit_stats(model, train)
    model.fit_data(train.tensors["future_action"], g)
    params = [p for n, p in model.named_parameters() if not n.startswith("encoder.")]
    opt = torch.optim.AdamW(params, lr=cfg.lr, weight_decay=cfg.weight_decay)
    sched = cosine_warmup_scheduler(opt, cfg.warmup_steps, cfg.steps)
    ema = EMA(model, cfg.ema_decay)
    hist: dict[str, Any] = {"train_loss": [], "val_loss": []}
    n = len(train)
    bs = min(cfg.batch_size, n)
    log_every = max(1, min(100, cfg.steps // 20))
    run, cnt = 0.0, 0
    t0 = time.perf_counter()
    model.train()
    bar = tqdm(range(cfg.steps), desc=f"train {model.KIND} {model.role}", disable=not cfg.progress, mininterval=0.5)
    for step in bar:
        idx = torch.randint(0, n, (bs,), generator=g)
        loss = model.loss(train.batch(idx), g)
        if not torch.isfinite(loss):
            raise FloatingPointError(f"non-finite training loss at step {step}: {float(loss)}")
        opt.zero_grad(set_to_none=True)
        loss.backward()
        if cfg.grad_clip > 0:
            torch.nn.utils.clip_grad_norm_(params, cfg.grad_clip)
        opt.step()
        sched.step()
        ema.update(model)
        run += loss.item()
        cnt += 1
        if cnt == log_every or step == cfg.steps - 1:
            hist["train_loss"].append((step + 1, run / cnt))
            bar.set_postfix(loss=f"{run / cnt:.4f}")
            run, cnt = 0.0, 0
        last = step == cfg.steps - 1
        if val is not None and len(val) and (last or (cfg.val_every and (step + 1) % cfg.val_every == 0)):
            ema.model.eval()
            vl = policy_val_loss(ema.model, val, cfg.val_max)
            hist["val_loss"].append((step + 1, vl))
            bar.write(f"step {step + 1}: val loss (EMA) {vl:.4f}")
    ema.copy_to(model)
    model.eval()
    hist.update(
        wall_s=time.perf_counter() - t0,
        train_windows=n,
        val_windows=0 if val is None else len(val),
        train_episodes=int(train.episode.unique().numel()),
        val_episodes=0 if val is None else int(val.episode.unique().numel()),
        train_config=asdict(cfg),
    )
    model.train_info.update(hist)
    return hist
