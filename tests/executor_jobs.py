"""Job functions for tests/test_executors.py, in a module of their own so that worker processes import them."""

from __future__ import annotations

import os
import signal
import uuid
from pathlib import Path
from typing import Any

import numpy as np

STEER_FREQ = 0.5  # rad per step of the scripted steering


def episode(job: dict[str, Any], shared: Any) -> dict[str, Any]:
    """A few steps of DSafeCarRacing-v0 from ``job["seed"]``, scripted actions; the shared model on seeded noise."""
    import gymnasium as gym
    import torch

    import dsafe_env  # noqa: F401

    seed, steps = job["seed"], job["steps"]
    env = gym.make("DSafeCarRacing-v0")
    obs, info = env.reset(seed=seed)
    states, reward = [], 0.0
    for t in range(steps):
        action = np.array([0.3 * np.sin(STEER_FREQ * t + seed), 0.4], dtype=np.float32)
        obs, r, _terminated, _truncated, info = env.step(action)
        states.append(obs["state"])
        reward += float(r)
    env.close()
    noise = torch.randn(4, 8, generator=torch.Generator().manual_seed(seed))
    with torch.no_grad():
        out = shared["model"](noise).numpy()
    return {"seed": seed, "states": np.stack(states), "reward": reward, "sdf": np.float32(info["sdf"]),
            "out": out, "tag": ("ep", seed)}


def _mark(folder: str, key: Any, what: str) -> None:
    Path(folder, f"{what}.{key}.{uuid.uuid4().hex}").touch()


def calls(folder: str | os.PathLike, what: str = "call") -> dict[int, int]:
    """How many times each job key left a ``what`` marker in ``folder``."""
    out: dict[int, int] = {}
    for p in Path(folder).glob(f"{what}.*"):
        key = int(p.name.split(".")[1])
        out[key] = out.get(key, 0) + 1
    return out


def _armed(job: dict[str, Any], name: str) -> bool:
    """True once: when the job's arm file ``name`` exists (it is removed)."""
    arm = Path(job["dir"], f"arm.{name}.{job['i']}")
    if arm.exists():
        arm.unlink()
        return True
    return False


def counting(job: dict[str, Any], shared: Any) -> dict[str, Any]:
    """``{"i", "square", "shared"}`` (``shared["name"]``); leaves a call marker; misbehaves once as its arm files say.

    Arm files ``arm.<what>.<i>`` in ``job["dir"]``: ``interrupt`` raises KeyboardInterrupt, ``flaky``
    raises RuntimeError, ``kill`` SIGKILLs the process that started this run, ``die`` ends this
    worker process; ``fail`` (never removed) raises ValueError every time.
    """
    i = job["i"]
    _mark(job["dir"], i, "call")
    Path(job["dir"], f"pid.{i}.{os.getpid()}").touch()
    if _armed(job, "interrupt"):
        raise KeyboardInterrupt(f"job {i} interrupted")
    if _armed(job, "flaky"):
        raise RuntimeError(f"job {i} is flaky")
    if Path(job["dir"], f"arm.fail.{i}").exists():
        raise ValueError(f"job {i} always fails")
    if _armed(job, "kill"):
        os.kill(job["main_pid"], signal.SIGKILL)
        signal.pause()  # in the main process itself: never reached
    if _armed(job, "die"):
        os._exit(3)
    return {"i": i, "square": np.array([i * i], dtype=np.int64), "shared": shared and shared["name"]}


def with_models(job: int) -> tuple[int, Any]:
    """A job for dsafe_agents.evaluation.workers.model_pool: the job and the worker's models."""
    from dsafe_agents.evaluation.workers import worker_models

    if job < 0:
        raise ValueError(f"negative job {job}")
    return job, worker_models()
