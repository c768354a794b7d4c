"""Loading trained models: any policy checkpoint, and the models shipped with the package."""

from __future__ import annotations

import os
from typing import Any

from dsafe_agents.baselines.base import BaselinePolicy, is_baseline_checkpoint
from dsafe_agents.baselines.bet import BehaviorTransformer
from dsafe_agents.baselines.lstm_gmm import LSTMGMM
from dsafe_agents.copilot import Copilot
from dsafe_agents.defaults import DEFAULTS_DIR, verify_shipped
from dsafe_agents.evaluator import Evaluator
from dsafe_agents.policy import DiffusionPolicy
from dsafe_agents.surrogate import BicycleModel

BASELINE_KINDS = (LSTMGMM, BehaviorTransformer)  # importing the classes registers their checkpoint kinds
ROLES = {"evaluator": Evaluator, "copilot": Copilot}


def load_baseline(path: str | os.PathLike, role: str | None = None) -> BaselinePolicy:
    """Load an LSTM-GMM or BET checkpoint; with ``role``, check it was trained as that component."""
    model = BaselinePolicy.load(path)
    if role is not None and model.role != role:
        raise ValueError(f"{path}: is a {model.KIND} {model.role!r}, expected a {role!r}")
    return model


def load_policy(path: str | os.PathLike, role: str | None = None) -> Any:
    """Any policy checkpoint: a diffusion evaluator or copilot, or a baseline (with ``role``, checked)."""
    if role is not None and role not in ROLES:
        raise ValueError(f"role must be one of {sorted(ROLES)} or None, got {role!r}")
    if is_baseline_checkpoint(path):
        return load_baseline(path, role)
    return (ROLES[role] if role else DiffusionPolicy).load(path)


def load_default_models() -> tuple[Evaluator, Copilot, BicycleModel]:
    """The shipped evaluator, copilot and surrogate ``F_hat`` (package data ``dsafe_agents/defaults``), each
    checked against the manifest's sha256."""
    ev, cp = DEFAULTS_DIR / "evaluator.pt", DEFAULTS_DIR / "copilot.pt"
    if not (ev.exists() and cp.exists()):
        raise FileNotFoundError(
            f"no shipped default models in {DEFAULTS_DIR}: pass trained ones, e.g. "
            "SharedAutonomyWrapper(env, evaluator=Evaluator.load(path), copilot=Copilot.load(path)), "
            "after `dsafe train evaluator|copilot --data ... --out ...`"
        )
    return Evaluator.load(verify_shipped(ev)), Copilot.load(verify_shipped(cp)), BicycleModel.default()
