"""Gymnasium environments of diffusion-safe.

Importing this package registers ``DSafeCarRacing-v0``; it is also reachable
as ``gym.make("dsafe_env:DSafeCarRacing-v0")``.
"""

from gymnasium.envs.registration import register, registry

from dsafe_env.certificate import SafetyCertificate

__all__ = ["SafetyCertificate"]
__version__ = "0.1.0"

if "DSafeCarRacing-v0" not in registry:
    register(
        id="DSafeCarRacing-v0",
        entry_point="dsafe_env.car_racing:DSafeCarRacing",
        max_episode_steps=1000,
    )

if "DSafeMapTrack-v0" not in registry:
    register(id="DSafeMapTrack-v0", entry_point="dsafe_env.map_track:DSafeMapTrack", max_episode_steps=1000)
