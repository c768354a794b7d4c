"""Optimiser helpers: the cosine learning-rate schedule with linear warm-up, and EMA weights."""

from __future__ import annotations

import copy
import math

import torch
from torch import nn


def cosine_warmup_factor(step: int, warmup_steps: int, total_steps: int, min_factor: float = 0.0) -> float:
    """LR multiplier: linear 0→1 over ``warmup_steps``, then cosine 1→``min_factor`` at ``total_steps``."""
    if step < warmup_steps:
        return (step + 1) / warmup_steps
    span = max(total_steps - warmup_steps, 1)
    prog = min((step - warmup_steps) / span, 1.0)
    return min_factor + (1 - min_factor) * 0.5 * (1 + math.cos(math.pi * prog))


def cosine_warmup_scheduler(
    optimizer: torch.optim.Optimizer, warmup_steps: int, total_steps: int, min_factor: float = 0.0
) -> torch.optim.lr_scheduler.LambdaLR:
    """:class:`torch.optim.lr_scheduler.LambdaLR` with :func:`cosine_warmup_factor`."""
    return torch.optim.lr_scheduler.LambdaLR(
        optimizer, lambda s: cosine_warmup_factor(s, warmup_steps, total_steps, min_factor)
    )


class EMA:
    """Exponential moving average of a module's parameters (the weights used for evaluation).

    The decay warms up as ``min(max_decay, (1 + n) / (10 + n))`` after ``n`` updates, so that
    a short run is not dominated by the random initialisation.
    """

    def __init__(self, model: nn.Module, max_decay: float = 0.999) -> None:
        if not 0.0 <= max_decay < 1.0:
            raise ValueError(f"max_decay must be in [0, 1), got {max_decay!r}")
        self.model = copy.deepcopy(model).eval()
        for p in self.model.parameters():
            p.requires_grad_(False)
        self.max_decay = max_decay
        self.updates = 0

    @property
    def decay(self) -> float:
        return min(self.max_decay, (1 + self.updates) / (10 + self.updates))

    @torch.no_grad()
    def update(self, model: nn.Module) -> None:
        d = self.decay
        for pe, p in zip(self.model.parameters(), model.parameters(), strict=True):
            if p.requires_grad:  # frozen parts (e.g. an embedded encoder) are copied, not averaged
                pe.mul_(d).add_(p.detach(), alpha=1 - d)
            else:
                pe.copy_(p)
        for be, b in zip(self.model.buffers(), model.buffers(), strict=True):
            be.copy_(b)
        self.updates += 1

    @torch.no_grad()
    def copy_to(self, model: nn.Module) -> None:
        """Write the averaged weights into ``model``."""
        for pe, p in zip(self.model.parameters(), model.parameters(), strict=True):
            p.copy_(pe)
