"""Component baselines of Sec. IV-B: LSTM-GMM and Behavior Transformer, drop-in evaluator / copilot backbones."""

from dsafe_agents.baselines.base import (
    BaselineConfig,
    BaselinePolicy,
    is_baseline_checkpoint,
)
from dsafe_agents.baselines.bet import BehaviorTransformer, BETConfig, focal_loss, kmeans
from dsafe_agents.baselines.lstm_gmm import LSTMGMM, LSTMGMMConfig
from dsafe_agents.baselines.training import train_baseline

BASELINES = {"lstm_gmm": (LSTMGMM, LSTMGMMConfig), "bet": (BehaviorTransformer, BETConfig)}

__all__ = [
    "BASELINES",
    "BETConfig",
    "BaselineConfig",
    "BaselinePolicy",
    "BehaviorTransformer",
    "LSTMGMM",
    "LSTMGMMConfig",
    "focal_loss",
    "is_baseline_checkpoint",
    "kmeans",
    "train_baseline",
]
