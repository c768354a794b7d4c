"""Glue for the ``dsafe train`` / ``dsafe eval`` commands: baseline options, construction and loading.

``dsafe train evaluator|copilot --model lstm_gmm|bet ...`` builds the baseline with the same role,
windows and ablation switches as the diffusion policy the command would otherwise train
(:func:`baseline_from_policy_config`), so the two are drop-in replacements.
"""

from __future__ import annotations

import argparse
from typing import Any

MODELS = ("diffusion", "lstm_gmm", "bet")


def add_model_arguments(p: argparse.ArgumentParser) -> None:
    """``--model`` (stored as ``args.backbone``) and the baselines' mode counts."""
    p.add_argument("--model", dest="backbone", choices=MODELS, default="diffusion",
                   help="backbone: the diffusion policy or a Sec. IV-B baseline (LSTM-GMM, Behavior Transformer)")
    p.add_argument("--num-modes", type=int, default=5, help="LSTM-GMM: mixture components")
    p.add_argument("--num-bins", type=int, default=16, help="BET: k-means action bins")


def baseline_from_policy_config(backbone: str, role: str, pcfg: Any, encoder: Any, args: Any = None):
    """An untrained baseline of kind ``backbone`` with the windows/switches of the diffusion config ``pcfg``."""
    from dsafe_agents.baselines import BASELINES

    if backbone not in BASELINES:
        raise ValueError(f"unknown baseline {backbone!r}, expected one of {sorted(BASELINES)}")
    cls, ccls = BASELINES[backbone]
    extra: dict[str, Any] = {}
    if args is not None:
        extra = {"num_modes": args.num_modes} if backbone == "lstm_gmm" else {"num_bins": args.num_bins}
    cfg = ccls(role=role, t_obs=pcfg.t_obs, t_pred=pcfg.t_pred, use_position=pcfg.use_position,
               use_vision=pcfg.use_vision, use_action_history=pcfg.use_action_history, latent_dim=pcfg.latent_dim,
               **extra)
    return cls(cfg, encoder=encoder)

