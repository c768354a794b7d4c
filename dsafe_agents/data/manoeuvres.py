"""Drives with recovery manoeuvres mixed in: the situations the recoverability check rolls out (beyond the paper).

A driver drives; every 2-6 s (``DRIVE_STEPS``) its drive is interrupted by one recovery manoeuvre of the
trigger's family (a constant steering command held with braking or coasting for the manoeuvre's horizon),
in ``SPRINT_SHARE`` of the cases after a sprint at full throttle with the driver's steering
(``SPRINT_STEPS``), so that fast states and hard braking from them are covered too, and the driver then
drives on. Every step is recorded: the data of the learned surrogate of the check
(:mod:`dsafe_agents.learned_surrogate`) and of its comparison with ``F_hat`` on the manoeuvres
(:func:`~dsafe_agents.learned_surrogate.compare_on_manoeuvres`).
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

DRIVE_STEPS = (20, 60)  # steps the driver drives between manoeuvres (drawn uniformly, 10 Hz)
SPRINT_STEPS = (5, 20)  # steps of a sprint at full throttle before a manoeuvre
SPRINT_SHARE = 0.4  # share of the manoeuvres that follow a sprint
FIRST_SEED = 3000  # track seeds of these drives: disjoint from the datasets' (1000+, 2000+) and every other range


@dataclass
class ManoeuvreDrives:
    """Recorded steps of one or more drives, time-first and concatenated.

    Attributes:
        states: ``(T, 5)`` env states ``[x, y, theta, vx, vy]`` before each action.
        actions: ``(T, 2)`` the actions taken.
        sdf: ``(T,)`` the certificate value ``V`` after each action (collision: -1).
        manoeuvre_start: ``(T,)`` whether a manoeuvre starts at the step.
        episode_ends: cumulative step counts at the end of each drive.
        seeds: the track seed of each drive.
    """

    states: np.ndarray
    actions: np.ndarray
    sdf: np.ndarray
    manoeuvre_start: np.ndarray
    episode_ends: np.ndarray
    seeds: np.ndarray

    def __len__(self) -> int:
        return len(self.states)


def _schedule(rng: np.random.Generator, steps: int, family: np.ndarray) -> list[tuple[str, np.ndarray | None]]:
    """What each of ``steps`` steps does: ``(kind, command)`` with kind ``drive``, ``sprint`` (the driver's steering at
    full throttle) or ``manoeuvre`` (its command)."""
    plan: list[tuple[str, np.ndarray | None]] = []
    while len(plan) < steps:
        plan += [("drive", None)] * int(rng.integers(*DRIVE_STEPS))
        if rng.random() < SPRINT_SHARE:
            plan += [("sprint", None)] * int(rng.integers(*SPRINT_STEPS))
        plan += [("manoeuvre", a) for a in family[rng.integers(len(family))]]
    return plan[:steps]


def manoeuvre_drive(env, driver, seed: int, steps: int, family: np.ndarray, rng: np.random.Generator,
                    ) -> dict[str, np.ndarray]:
    """One drive of ``driver`` (a driver object) on ``env`` (``DSafeCarRacing-v0``), ``steps`` steps at most,
    with manoeuvres of ``family`` ``(B, H, 2)`` mixed in; its arrays (:class:`ManoeuvreDrives`' fields)."""
    obs, info = env.reset(seed=seed)
    driver.reset(env, seed=seed)
    states, actions, sdf, starts, previous = [], [], [], [], "drive"
    for kind, command in _schedule(rng, steps, family):
        a = np.asarray(driver.act(obs, info), np.float32)
        if kind == "sprint":
            a = np.array([a[0], 1.0], np.float32)
        elif kind == "manoeuvre":
            a = np.asarray(command, np.float32)
        states.append(np.asarray(obs["state"], np.float64).copy())
        actions.append(a)
        starts.append(kind == "manoeuvre" and previous != "manoeuvre")
        previous = kind
        obs, _, term, trunc, info = env.step(a)
        sdf.append(-1.0 if info["collision"] else float(info["sdf"]))
        if term or trunc:
            break
    return {"states": np.array(states).reshape(-1, 5), "actions": np.array(actions, np.float32).reshape(-1, 2),
            "sdf": np.array(sdf), "manoeuvre_start": np.array(starts, bool)}


def collect_manoeuvre_drives(drivers: Sequence[str], seeds: Sequence[int], *, steps: int, family: np.ndarray,
                             seed: int = 0, progress: bool = False) -> ManoeuvreDrives:
    """Every driver of ``drivers`` (``make_driver`` specs) on every track seed of ``seeds``, ``steps`` steps a drive,
    with manoeuvres of ``family`` mixed in; ``seed`` seeds the interruptions."""
    import gymnasium as gym

    import dsafe_env  # noqa: F401
    from dsafe_agents.drivers import make_driver

    if steps < 1:
        raise ValueError(f"steps must be >= 1, got {steps!r}")
    jobs = [(d, int(s)) for d in drivers for s in seeds]
    if not jobs:
        raise ValueError(f"no drives: drivers {list(drivers)!r}, seeds {list(seeds)!r}")
    rng = np.random.default_rng(seed)
    env = gym.make("DSafeCarRacing-v0", max_episode_steps=steps)
    loop = jobs
    if progress:
        from tqdm import tqdm

        loop = tqdm(jobs, desc="manoeuvre drives", unit="drive")
    drives = [manoeuvre_drive(env, make_driver(d), s, steps, family, rng) for d, s in loop]
    env.close()
    cat = {k: np.concatenate([d[k] for d in drives]) for k in drives[0]}
    return ManoeuvreDrives(**cat, episode_ends=np.cumsum([len(d["sdf"]) for d in drives]),
                           seeds=np.array([s for _, s in jobs]))
