"""Stable-Baselines3 policies as drivers, and the observation wrapper they are trained with.

An RL agent trained on purpose for a short budget drives badly in its own
ways (weaving, stalling, leaving the road): a useful imperfect "human" for the
handover benchmark, whose failures are not the hand-written ones of
:mod:`dsafe_agents.drivers.human`.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import gymnasium as gym
import numpy as np

ALGORITHMS = ("PPO", "SAC", "TD3", "A2C", "DDPG")


class StateObservation(gym.ObservationWrapper):
    """Keep only ``obs["state"]`` (a ``(5,)`` Box): what a state-only SB3 policy sees."""

    def __init__(self, env: gym.Env) -> None:
        super().__init__(env)
        self.observation_space = env.observation_space["state"]

    def observation(self, observation: dict) -> np.ndarray:
        return observation["state"]


class SB3Driver:
    """A driver around a Stable-Baselines3 model, through ``model.predict``.

    The env's observation is cut to what the model was trained on: a ``(5,)``
    Box model gets ``obs["state"]``, a Dict model gets the keys of its space.

    Args:
        model: any SB3 model (``predict`` and ``observation_space``).
        deterministic: use the policy's mean action.
        name: the driver's name (default ``sb3:<Algorithm>``).
    """

    def __init__(self, model: Any, deterministic: bool = True, name: str | None = None) -> None:
        self.model = model
        self.deterministic = deterministic
        self.name = name or f"sb3:{type(model).__name__}"
        self.path: str | None = None
        space = model.observation_space
        if isinstance(space, gym.spaces.Dict):
            self._keys: list[str] | None = list(space.spaces)
        elif isinstance(space, gym.spaces.Box) and space.shape == (5,):
            self._keys = None
        else:
            raise ValueError(f"SB3Driver supports models on the state (Box (5,)) or a Dict of the env's keys; "
                             f"got observation space {space}")

    @classmethod
    def load(cls, path: str | Path, algorithm: str | None = None, deterministic: bool = True) -> SB3Driver:
        """Load a model saved with ``model.save(path)``.

        Without ``algorithm``, the classes of :data:`ALGORITHMS` are tried in order.
        """
        import stable_baselines3 as sb3

        p = Path(path)
        if not p.exists() and p.with_suffix(".zip").exists():
            p = p.with_suffix(".zip")
        if not p.exists():
            raise ValueError(f"no saved SB3 model at {path}")
        names = [algorithm] if algorithm else list(ALGORITHMS)
        errors = []
        for n in names:
            try:
                model = getattr(sb3, n).load(str(p), device="cpu")
            except Exception as e:  # the wrong algorithm class fails in several ways
                errors.append(f"{n}: {type(e).__name__}")
                continue
            d = cls(model, deterministic=deterministic, name=f"sb3:{n}:{p.name}")
            d.path = str(p)
            return d
        raise ValueError(f"could not load {p} as any of {names} ({'; '.join(errors)})")

    def params(self) -> dict:
        return {"algorithm": type(self.model).__name__, "path": self.path, "deterministic": self.deterministic}

    def reset(self, env: Any, seed: int | None = None) -> None:
        return None

    def act(self, obs: dict, info: dict | None = None) -> np.ndarray:
        o = obs["state"] if self._keys is None else {k: obs[k] for k in self._keys}
        action, _ = self.model.predict(o, deterministic=self.deterministic)
        return np.asarray(action, dtype=np.float32)
