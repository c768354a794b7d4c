"""The end of an episode is final: ``step`` after ``terminated`` or ``truncated`` raises until ``reset``.

The envs refuse a ``step`` after they have returned ``terminated=True`` themselves. Truncation is
decided outside the env, by the ``TimeLimit`` wrapper that ``gym.make`` adds, so ``gym.make`` also
adds :class:`EpisodeGuard` (registered as an additional wrapper of both envs) outside it: a
``gym.make``'d env refuses a ``step`` after either end.
"""

from __future__ import annotations

from typing import Any

import gymnasium as gym
from gymnasium.envs.registration import WrapperSpec


class EpisodeEndedError(gym.error.ResetNeeded, RuntimeError):
    """``step`` was called after the episode ended; ``reset`` starts the next one."""


def episode_ended_message(env_name: str, how: str) -> str:
    """The error text of a ``step`` after the episode ended (``how``: ``"terminated"`` or ``"truncated"``)."""
    return f"{env_name}.step() called after the episode ended ({how}=True): call env.reset() to start a new one"


class EpisodeGuard(gym.Wrapper, gym.utils.RecordConstructorArgs):
    """Raises :class:`EpisodeEndedError` on a ``step`` after ``terminated`` or ``truncated``, until ``reset``."""

    def __init__(self, env: gym.Env) -> None:
        gym.utils.RecordConstructorArgs.__init__(self)
        gym.Wrapper.__init__(self, env)
        self._ended: str | None = None

    def reset(self, *, seed: int | None = None, options: dict[str, Any] | None = None):
        out = self.env.reset(seed=seed, options=options)
        self._ended = None
        return out

    def step(self, action: Any):
        if self._ended is not None:
            name = self.spec.id if self.spec is not None else type(self.unwrapped).__name__
            raise EpisodeEndedError(episode_ended_message(name, self._ended))
        obs, reward, terminated, truncated, info = self.env.step(action)
        if terminated or truncated:
            self._ended = "terminated" if terminated else "truncated"
        return obs, reward, terminated, truncated, info


GUARD_SPEC = WrapperSpec(name="EpisodeGuard", entry_point="dsafe_env.episode:EpisodeGuard", kwargs={})
