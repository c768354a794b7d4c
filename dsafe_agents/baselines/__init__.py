"""Component baselines of Sec. IV-B: LSTM-GMM and Behavior Transformer, drop-in evaluator / copilot backbones.

``dsafe train evaluator|copilot --model lstm_gmm|bet ...`` builds the baseline with the same role, windows and
ablation switches as the diffusion policy the command would otherwise train (:func:`baseline_from_policy_config`),
so the two are drop-in replacements.
"""

from typing import Any

from dsafe_agents.baselines.base import (
    BaselineConfig,
    BaselinePolicy,
    is_baseline_checkpoint,
)
from dsafe_agents.baselines.bet import BehaviorTransformer, BETConfig, focal_loss, kmeans
from dsafe_agents.baselines.lstm_gmm import LSTMGMM, LSTMGMMConfig

BASELINES = {"lstm_gmm": (LSTMGMM, LSTMGMMConfig), "bet": (BehaviorTransformer, BETConfig)}


def baseline_from_policy_config(backbone: str, role: str, pcfg: Any, encoder: Any, options: Any = None) -> Any:
    """An untrained baseline of kind ``backbone`` with the windows/switches of the diffusion config ``pcfg``;
    ``options`` (e.g. a ``PolicyJob``) gives its ``num_modes`` (LSTM-GMM) or ``num_bins`` (BET)."""
    if backbone not in BASELINES:
        raise ValueError(f"unknown baseline {backbone!r}, expected one of {sorted(BASELINES)}")
    cls, ccls = BASELINES[backbone]
    extra: dict[str, Any] = {}
    if options is not None:
        extra = {"num_modes": options.num_modes} if backbone == "lstm_gmm" else {"num_bins": options.num_bins}
    cfg = ccls(role=role, t_obs=pcfg.t_obs, t_pred=pcfg.t_pred, use_position=pcfg.use_position,
               use_vision=pcfg.use_vision, use_action_history=pcfg.use_action_history, latent_dim=pcfg.latent_dim,
               **extra)
    return cls(cfg, encoder=encoder)

__all__ = [
    "BASELINES",
    "BETConfig",
    "BaselineConfig",
    "BaselinePolicy",
    "BehaviorTransformer",
    "baseline_from_policy_config",
    "LSTMGMM",
    "LSTMGMMConfig",
    "focal_loss",
    "is_baseline_checkpoint",
    "kmeans",
]
