"""Drive-offs from a standstill, and a reference driver as the witness that the real car has one.

A car *drives off* when it reaches :data:`DRIVE_OFF_SPEED` (10 units/s) within :data:`DRIVE_OFF_TIME` (3 s) of
standing still (:func:`drive_off_step`). CarRacing's car has no reverse gear, so from some standstills nothing
drives off: right behind an obstacle, or facing the road's edge. :func:`witness` tells them apart on the real car:
it drives a reference driver alone from the pose at a standstill, and a pose it drives off from without failing
has a way off. The start-state benchmark (:mod:`~dsafe_agents.evaluation.start_states`) asks it of every start,
the drives (:mod:`~dsafe_agents.evaluation.drives`) of every pose where the copilot stalled the car.
"""

from __future__ import annotations

from typing import Any

import numpy as np

from dsafe_env.kinematics import CONTROL_PERIOD

DRIVE_OFF_SPEED = 10.0  # world units/s a standing car must reach to count as driving off
DRIVE_OFF_TIME = 3.0  # s within which it must reach it
STEP_RATE = round(1 / CONTROL_PERIOD)  # steps per second (10 Hz)
DRIVE_OFF_STEPS = round(DRIVE_OFF_TIME * STEP_RATE)


def failed(info: dict[str, Any]) -> bool:
    """Whether a step's ``info`` is a failure: the car off the safe set (``V <= 0``) or touching an obstacle."""
    return bool(info["sdf"] <= 0 or info["collision"])


def drive_off_step(speeds: list[float]) -> int | None:
    """The steps it took the car to first reach :data:`DRIVE_OFF_SPEED` (speeds in units/s, one per step; None:
    never)."""
    return next((t + 1 for t, v in enumerate(speeds) if v >= DRIVE_OFF_SPEED), None)


def drives_off(speeds: list[float]) -> bool:
    """Whether the car reached :data:`DRIVE_OFF_SPEED` within :data:`DRIVE_OFF_TIME`."""
    first = drive_off_step(speeds)
    return first is not None and first <= DRIVE_OFF_STEPS


def found_way_off(drive_off: bool, failure_step: int | None) -> bool:
    """Whether a drive from a standstill is a way off it: the car drove off and never failed."""
    return bool(drive_off) and failure_step is None


def drive_steps(env: Any, act: Any, steps: int, reset: tuple[Any, dict[str, Any]]) -> dict[str, Any]:
    """Drive ``env`` from its ``reset`` ``(obs, info)`` with ``act(obs, info) -> action`` for at most ``steps``
    steps: ``speeds`` (units/s, one per step), ``failure_step`` (the first failing step; None: none), ``distance``
    (the path length, world units), ``min_sdf`` (the least ``V``), the last ``state`` and the last ``info``."""
    obs, info = reset
    speeds, failure, distance, min_sdf = [], None, 0.0, float(info["sdf"])
    state = env.unwrapped.car_state()
    for t in range(steps):
        obs, _, term, trunc, info = env.step(act(obs, info))
        speeds.append(float(info["speed"]))
        new = env.unwrapped.car_state()
        distance, state = distance + float(np.linalg.norm(new[:2] - state[:2])), new
        min_sdf = min(min_sdf, float(info["sdf"]))
        if failure is None and failed(info):
            failure = t
        if term or trunc:
            break
    return {"speeds": speeds, "failure_step": failure, "distance": distance, "min_sdf": min_sdf, "state": state,
            "info": info}


def witness(driver: str, track_seed: int, pose: Any, *, steps: int = DRIVE_OFF_STEPS,
            env_kwargs: dict[str, Any] | None = None) -> dict[str, Any]:
    """``driver`` alone for ``steps`` steps from a standstill at ``pose`` ``[x, y, theta]`` on ``track_seed``:
    ``drive_off`` (:func:`drives_off`), ``failure_step`` (the first failing step; None: none) and ``witnessed``
    (:func:`found_way_off`)."""
    import gymnasium as gym

    import dsafe_env  # noqa: F401
    from dsafe_agents.drivers import make_driver

    env = gym.make("DSafeCarRacing-v0", max_episode_steps=steps, **(env_kwargs or {}))
    human = make_driver(driver)
    reset = env.reset(seed=int(track_seed), options={"start_pose": [float(v) for v in pose]})
    human.reset(env, seed=int(track_seed))
    run = drive_steps(env, human.act, steps, reset)
    env.close()
    off = drives_off(run["speeds"])
    return {"drive_off": off, "failure_step": run["failure_step"], "witnessed": found_way_off(off, run["failure_step"])}
