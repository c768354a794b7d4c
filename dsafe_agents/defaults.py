"""The models shipped with the package (``dsafe_agents/defaults``): export, manifest and a quick re-check.

``dsafe ship`` writes the evaluator and copilot checkpoints in half precision
(loaded back into float32 weights), the fitted surrogate, and
``manifest.json`` with the source files, sizes, checksums, the command, the
code revision, the measured metrics and a :func:`quick_check` of the exported
files. The test suite re-runs :func:`quick_check` and compares it with the
manifest, so a shipped file that no longer behaves as it did when it was
measured is noticed.
"""

from __future__ import annotations

import hashlib
import json
from pathlib import Path
from typing import Any

import numpy as np
import torch

DEFAULTS_DIR = Path(__file__).parent / "defaults"
CHECK_SEEDS = (900_001, 900_002, 900_003)
CHECK_WARMUP = 40  # steps the expert drives before the check's windows are taken


def half_precision(obj: Any) -> Any:
    """A copy of a checkpoint payload with every floating tensor in float16."""
    if isinstance(obj, torch.Tensor):
        return obj.half() if obj.is_floating_point() else obj
    if isinstance(obj, dict):
        return {k: half_precision(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return type(obj)(half_precision(v) for v in obj)
    return obj


def code_revision(root: Path | None = None) -> str:
    """The package's git commit, with ``+dirty`` when its code has changes that are not committed.

    Untracked files under the two packages count too (a new module the run imported), so a manifest never
    names a commit that lacks code the run used; the shipped files (``dsafe_agents/defaults``) do not.
    ``unknown`` outside a git checkout. ``root``: the checkout (default: the one this package is in).
    """
    import subprocess

    root = Path(root) if root is not None else Path(__file__).resolve().parent.parent
    try:
        head = subprocess.run(["git", "rev-parse", "HEAD"], capture_output=True, text=True, check=True,
                              cwd=root).stdout.strip()
        changes = subprocess.run(["git", "status", "--porcelain", "--", "dsafe_agents", "dsafe_env",
                                  ":(exclude)dsafe_agents/defaults"],  # the shipped files are outputs, not code
                                 capture_output=True, text=True, check=True, cwd=root).stdout.strip()
    except (OSError, subprocess.CalledProcessError):
        return "unknown"
    return head + ("+dirty" if changes else "")


def sha256(path: Path) -> str:
    return hashlib.sha256(Path(path).read_bytes()).hexdigest()


def quick_check(evaluator: Any, copilot: Any, dynamics: Any) -> dict[str, float]:
    """Deterministic figures of the models on a few fixed situations (seeded, a few seconds).

    For each seed, the expert drives ``CHECK_WARMUP`` steps through the wrapper in ``human_only``
    mode; from the recorded windows the evaluator's risk score and the guided copilot plan's
    horizon certificate (Eq. 3) and first action are measured, with the paper's guidance (``GuidanceConfig()``:
    a check of the models, not of the wrapper's settings).
    """
    import gymnasium as gym

    import dsafe_env  # noqa: F401
    from dsafe_agents.drivers import make_driver
    from dsafe_agents.guidance import GuidanceConfig
    from dsafe_agents.handover import guided_plan
    from dsafe_agents.risk import horizon_certificate
    from dsafe_agents.wrapper import SharedAutonomyConfig, SharedAutonomyWrapper

    risk, cert_min, steer = [], [], []
    for seed in CHECK_SEEDS:
        env = SharedAutonomyWrapper(gym.make("DSafeCarRacing-v0"), evaluator, copilot, dynamics,
                                    config=SharedAutonomyConfig(method="human_only", sampler_steps=10))
        driver = make_driver("expert")
        obs, info = env.reset(seed=seed)
        driver.reset(env, seed=seed)
        for _ in range(CHECK_WARMUP):
            obs, _, _, _, info = env.step(driver.act(obs, info))
        risk.append(info["assist"]["risk"])
        ctx = env.decision_context()
        cert = env.unwrapped.certificate
        plan, _ = guided_plan(copilot, ctx["copilot_window"], ctx["state"], cert, dynamics, 1.0, None,
                              GuidanceConfig(), ctx["prev_action"],
                              torch.Generator().manual_seed(seed), 4, 10)
        cert_min.append(float(horizon_certificate(cert, dynamics, ctx["state"], plan, ctx["prev_action"]).mean()))
        steer.append(float(plan[:, 0, 0].mean()))
        env.close()
    return {"risk_mean": float(np.mean(risk)), "copilot_min_certificate_mean": float(np.mean(cert_min)),
            "copilot_first_steer_mean": float(np.mean(steer))}


def write_manifest(path: Path, manifest: dict[str, Any]) -> None:
    tmp = path.with_suffix(".tmp")
    tmp.write_text(json.dumps(manifest, indent=1, default=str))
    tmp.replace(path)
