"""Shipping trained models as the package's defaults: export, configuration, manifest and a quick re-check.

:func:`ship` writes into a defaults folder (the package's ``dsafe_agents/defaults`` unless told otherwise):
the evaluator and copilot checkpoints in half precision (loaded back into float32 weights), the fitted
surrogate, ``config.json`` (the shared-autonomy configuration the shipped models are used with, read
by every ``SharedAutonomyConfig()``) and ``manifest.json`` with the sources, sizes, checksums, the
command, the code revision, measured metrics and a :func:`quick_check` of the exported files. The test
suite re-runs :func:`quick_check` and compares it with the manifest, so a shipped file that does not
behave as it did when it was measured is noticed.
"""

from __future__ import annotations

import json
import shutil
import subprocess
from dataclasses import replace
from pathlib import Path
from typing import Any

import numpy as np
import torch

from dsafe_agents.controller import SharedAutonomyConfig
from dsafe_agents.guidance import GuidanceConfig
from dsafe_agents.shipped import sha256

CHECK_SEEDS = (900_001, 900_002, 900_003)
CHECK_WARMUP = 40  # steps the expert drives before the check's windows are taken
CHECK_PLANS = 4  # guided copilot plans per check situation
CHECK_SAMPLER = {"sampler.kind": "ddim", "sampler.steps": 10}  # the check's fixed reverse chain
RECOVERY_SURROGATE = "recovery_surrogate.pt"  # the shipped name of the recoverability check's learned surrogate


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
    root = Path(root) if root is not None else Path(__file__).resolve().parents[2]
    try:
        head = subprocess.run(["git", "rev-parse", "HEAD"], capture_output=True, text=True, check=True,
                              cwd=root).stdout.strip()
        changes = subprocess.run(["git", "status", "--porcelain", "--", "dsafe_agents", "dsafe_env",
                                  ":(exclude)dsafe_agents/defaults"],  # the shipped files are outputs, not code
                                 capture_output=True, text=True, check=True, cwd=root).stdout.strip()
    except (OSError, subprocess.CalledProcessError):
        return "unknown"
    return head + ("+dirty" if changes else "")


def quick_check(evaluator: Any, copilot: Any, dynamics: Any, config: SharedAutonomyConfig | None = None,
                ) -> dict[str, float]:
    """Deterministic figures of the models on a few fixed situations (seeded, a few seconds).

    For each seed, the expert drives ``CHECK_WARMUP`` steps through the wrapper in ``human_only``
    mode with ``config``'s risk trigger (Eq. 3-4); from the recorded windows the evaluator's risk score and the guided
    copilot plans' (the draws the selection chooses from, :meth:`PlanRequest.draws`) horizon certificate (Eq. 3) and
    first action are measured, with the paper's guidance and no margin (:meth:`GuidanceConfig.paper`,
    :meth:`MarginConfig.paper`: a check of the models, not of the shipped settings).
    """
    import gymnasium as gym

    import dsafe_env  # noqa: F401
    from dsafe_agents.controller.selection import PlanRequest
    from dsafe_agents.drivers import make_driver
    from dsafe_agents.risk import MarginConfig, ReplanContext, horizon_certificate
    from dsafe_agents.wrapper import SharedAutonomyWrapper

    cfg = (config or SharedAutonomyConfig()).override({"method": "human_only", "trigger.kind": "risk", **CHECK_SAMPLER})
    risk, cert_min, steer = [], [], []
    for seed in CHECK_SEEDS:
        env = SharedAutonomyWrapper(gym.make("DSafeCarRacing-v0"), evaluator, copilot, dynamics, config=cfg)
        driver = make_driver("expert")
        obs, info = env.reset(seed=seed)
        driver.reset(env, seed=seed)
        for _ in range(CHECK_WARMUP):
            obs, _, _, _, info = env.step(driver.act(obs, info))
        risk.append(info["assist"]["risk"])
        ctx = env.decision_context()
        cert = env.unwrapped.certificate
        context = ReplanContext(ctx["state"], cert, dynamics, ctx["prev_action"])
        plan = PlanRequest(copilot, ctx["copilot_window"], context, 1.0, None, GuidanceConfig.paper(),
                           cfg.sampler.build(), replace(cfg.selection, candidates=CHECK_PLANS), MarginConfig.paper(),
                           generator=torch.Generator().manual_seed(seed)).draws()
        cert_min.append(float(horizon_certificate(cert, dynamics, ctx["state"], plan, ctx["prev_action"]).mean()))
        steer.append(float(plan[:, 0, 0].mean()))
        env.close()
    return {"risk_mean": float(np.mean(risk)), "copilot_min_certificate_mean": float(np.mean(cert_min)),
            "copilot_first_steer_mean": float(np.mean(steer))}


def write_json(path: Path, doc: Any) -> Path:
    """Write ``doc`` as indented JSON atomically (temp file + rename)."""
    tmp = path.with_name(f".{path.name}.tmp")
    tmp.write_text(json.dumps(doc, indent=1, default=str) + "\n")
    tmp.replace(path)
    return path


def _file_entry(path: Path, source: Any) -> dict[str, Any]:
    return {"source": str(source), "bytes": path.stat().st_size, "sha256": sha256(path)}


def _students(students: dict[str, Path]) -> dict[str, tuple[Any, Path]]:
    """``{<role>_student.pt: (model, source)}`` for the students to ship, each loaded and checked to be one."""
    from dsafe_agents.loading import ROLES, SHIPPED_CHECKPOINTS

    out = {}
    for role, path in students.items():
        if f"{role}_student.pt" not in SHIPPED_CHECKPOINTS.get(role, ()):
            shipping = [r for r, names in SHIPPED_CHECKPOINTS.items() if f"{r}_student.pt" in names]
            raise ValueError(f"only the {' and '.join(shipping)} ship a student, got one for {role!r}")
        model = ROLES[role].load(path)
        if model.config.distilled_steps is None:
            raise ValueError(f"{path}: is the {role}'s teacher, not a few-step student (`dsafe train student`)")
        out[f"{role}_student.pt"] = (model, Path(path))
    return out


def ship(
    out: Path,
    *,
    evaluator: Path,
    copilot: Path,
    dynamics: Path,
    config: SharedAutonomyConfig,
    built_by: str = "",
    metrics: dict[str, Any] | None = None,
    pipeline: dict[str, Any] | None = None,
    students: dict[str, Path] | None = None,
    recovery_surrogate: Path | None = None,
) -> dict[str, Any]:
    """Write the defaults folder ``out`` (module docstring) and return its manifest.

    ``students`` maps a role to the checkpoint of its few-step student (``dsafe train student``), shipped as
    ``<role>_student.pt`` (the evaluator's: :data:`~dsafe_agents.loading.SHIPPED_CHECKPOINTS`).
    ``recovery_surrogate`` is the learned surrogate of the recoverability check (``dsafe fit-recovery-surrogate``),
    shipped as ``recovery_surrogate.pt``. The ``models`` section of ``config`` and its
    ``trigger.recovery.surrogate`` may name only files shipped here. Every input is loaded and checked before
    anything is written; each file is replaced atomically.
    """
    from dsafe_agents.copilot import Copilot
    from dsafe_agents.evaluator import Evaluator
    from dsafe_agents.learned_surrogate import LearnedSurrogate
    from dsafe_agents.models.checkpoint import save_checkpoint
    from dsafe_agents.surrogate import BicycleModel

    ev, cp = Evaluator.load(evaluator), Copilot.load(copilot)
    BicycleModel.load(dynamics)  # refuse a bad surrogate file before writing anything
    shipping = {"evaluator.pt": (ev, evaluator), "copilot.pt": (cp, copilot),
                **_students(students or {})}
    named = config.trigger.recovery.surrogate
    if recovery_surrogate is not None:
        LearnedSurrogate.load(recovery_surrogate)  # refuse a bad file before writing anything
        if named is not None and Path(named).resolve() == Path(recovery_surrogate).resolve():
            named = RECOVERY_SURROGATE  # a run's config names its own file: shipped under the shipped name
            config = config.override({"trigger.recovery.surrogate": named})
    if named is not None and (recovery_surrogate is None or named != RECOVERY_SURROGATE):
        raise ValueError(f"config trigger.recovery.surrogate={named!r} is not shipped here: pass the file as "
                         f"--recovery-surrogate (shipped as {RECOVERY_SURROGATE}), or --set "
                         "trigger.recovery.surrogate=null")
    for role in ("evaluator", "copilot"):
        if getattr(config.models, role) not in shipping:
            raise ValueError(f"config models.{role}={getattr(config.models, role)!r} is not among the files shipped "
                             f"({', '.join(shipping)}): pass its student, or --set models.{role}={role}.pt")
    out.mkdir(parents=True, exist_ok=True)
    files = {}
    for name, (model, src) in shipping.items():
        files[name] = _file_entry(save_checkpoint(half_precision(model.to_payload()), out / name), src)
    tmp = out / ".bicycle.json.tmp"
    shutil.copyfile(dynamics, tmp)
    tmp.replace(out / "bicycle.json")
    files["bicycle.json"] = _file_entry(out / "bicycle.json", dynamics)
    if recovery_surrogate is not None:
        tmp = out / f".{RECOVERY_SURROGATE}.tmp"
        shutil.copyfile(recovery_surrogate, tmp)
        tmp.replace(out / RECOVERY_SURROGATE)
        files[RECOVERY_SURROGATE] = _file_entry(out / RECOVERY_SURROGATE, recovery_surrogate)
    files["config.json"] = _file_entry(write_json(out / "config.json", config.to_dict()), "dsafe ship")
    # the check runs on the exported (half-precision) files, as a user loads them
    shipped = (Evaluator.load(out / "evaluator.pt"), Copilot.load(out / "copilot.pt"),
               BicycleModel.load(out / "bicycle.json"))
    manifest = {
        "built_by": built_by, "code_revision": code_revision(), "files": files,
        "total_bytes": sum(f["bytes"] for f in files.values()),
        **{f"{name.removesuffix('.pt')}_train_info": model.train_info for name, (model, _) in shipping.items()},
        "metrics": metrics or {}, "quick_check": quick_check(*shipped, config),
    }
    if pipeline is not None:
        manifest["pipeline"] = pipeline
    write_json(out / "manifest.json", manifest)
    return manifest
