"""Loading trained models: any policy checkpoint, and the models shipped with the package."""

from __future__ import annotations

import os
from typing import Any

from dsafe_agents.baselines.base import BaselinePolicy, is_baseline_checkpoint
from dsafe_agents.baselines.bet import BehaviorTransformer
from dsafe_agents.baselines.lstm_gmm import LSTMGMM
from dsafe_agents.copilot import Copilot
from dsafe_agents.evaluator import Evaluator
from dsafe_agents.policy import DiffusionPolicy
from dsafe_agents.shipped import DEFAULTS_DIR, shipped, verify_shipped
from dsafe_agents.surrogate import BicycleModel

BASELINE_KINDS = (LSTMGMM, BehaviorTransformer)  # importing the classes registers their checkpoint kinds
ROLES = {"evaluator": Evaluator, "copilot": Copilot}
# per role, the checkpoints `dsafe ship` may write: the evaluator and its few-step student (`dsafe train student`), the
# copilot (a copilot's student also partially diffuses from k_rho < K, which it is not distilled for)
SHIPPED_CHECKPOINTS = {"evaluator": ("evaluator.pt", "evaluator_student.pt"), "copilot": ("copilot.pt",)}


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


def check_shipped_name(role: str, name: str) -> str:
    """``name`` when it is one of the checkpoints ``dsafe ship`` writes for ``role``, else ValueError."""
    if name not in SHIPPED_CHECKPOINTS[role]:
        raise ValueError(f"models.{role} must be one of {SHIPPED_CHECKPOINTS[role]}, got {name!r}")
    return name


def load_default_models(evaluator: str | None = None, copilot: str | None = None,
                        ) -> tuple[Evaluator, Copilot, BicycleModel]:
    """The shipped evaluator, copilot and surrogate ``F_hat`` (package data ``dsafe_agents/defaults``), each
    checked against the manifest's sha256.

    ``evaluator`` and ``copilot`` name the shipped checkpoints of :data:`SHIPPED_CHECKPOINTS` to load (the
    ``models`` section of the shared-autonomy config; None: its shipped value).
    """
    chosen = {"evaluator": evaluator, "copilot": copilot}
    paths = {role: DEFAULTS_DIR / check_shipped_name(role, shipped(f"models.{role}") if name is None else name)
             for role, name in chosen.items()}
    missing = [p.name for p in paths.values() if not p.exists()]
    if missing:
        raise FileNotFoundError(
            f"no shipped {' or '.join(missing)} in {DEFAULTS_DIR}: pass trained models, e.g. "
            "SharedAutonomyWrapper(env, evaluator=Evaluator.load(path), copilot=Copilot.load(path)), "
            "after `dsafe train evaluator|copilot|student --data ... --out ...`, or ship them with `dsafe ship`"
        )
    return (Evaluator.load(verify_shipped(paths["evaluator"])), Copilot.load(verify_shipped(paths["copilot"])),
            BicycleModel.default())
