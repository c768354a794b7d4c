"""Gymnasium environments of diffusion-safe.

Importing this package registers ``DSafeCarRacing-v0`` and ``DSafeMapTrack-v0``; they are also
reachable as ``gym.make("dsafe_env:DSafeCarRacing-v0")``. ``gym.make`` wraps both in
:class:`~dsafe_env.episode.EpisodeGuard` (outside its ``TimeLimit``), so that a ``step`` after
``terminated`` or ``truncated`` raises :class:`~dsafe_env.episode.EpisodeEndedError`.
"""

from gymnasium.envs.registration import register, registry

from dsafe_env.certificate import SafetyCertificate
from dsafe_env.episode import GUARD_SPEC, EpisodeEndedError, EpisodeGuard

__all__ = ["EpisodeEndedError", "EpisodeGuard", "SafetyCertificate"]
__version__ = "0.1.0"

if "DSafeCarRacing-v0" not in registry:
    register(
        id="DSafeCarRacing-v0",
        entry_point="dsafe_env.car_racing:DSafeCarRacing",
        max_episode_steps=1000,
        additional_wrappers=(GUARD_SPEC,),
    )

if "DSafeMapTrack-v0" not in registry:
    register(
        id="DSafeMapTrack-v0",
        entry_point="dsafe_env.map_track:DSafeMapTrack",
        max_episode_steps=1000,
        additional_wrappers=(GUARD_SPEC,),
    )
