"""The driver interface, the static map a driver may read, and adapters.

A *driver* is anything a person could be at the wheel: it has
``reset(env, seed)``, called once after every ``env.reset``, and
``act(obs, info) -> np.ndarray`` of shape ``(2,)`` = ``[a_s, a_v]`` (the env's
action: ``a_s = +1`` steers right, ``a_v > 0`` throttle, ``a_v < 0`` brake).

A driver sees only what a person would: the observation, the info dict and the
static map (:class:`StaticMap`: track centreline, headings, half width,
obstacles and the safety certificate), never the simulator's internals.
:func:`as_driver` turns any callable ``obs -> action`` and any
Stable-Baselines3 model into a driver; :func:`check_action` is the one place
where a driver's output is validated (NaN or wrong shape is reported with the
driver's name and the step).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any, Protocol, runtime_checkable

import numpy as np


@runtime_checkable
class Driver(Protocol):
    """What the environment loop needs from a driver."""

    def reset(self, env: Any, seed: int | None = None) -> None: ...

    def act(self, obs: dict, info: dict | None = None) -> np.ndarray: ...


def driver_name(driver: Any) -> str:
    """A readable name: the driver's ``name`` attribute, else its class name."""
    return str(getattr(driver, "name", None) or type(driver).__name__)


def check_action(action: Any, driver: Any, step: int) -> np.ndarray:
    """Validate a driver's output: a finite ``(2,)`` array, returned as float32.

    Raises:
        ValueError: naming the driver and the step when the action is not a
            finite array of shape ``(2,)``.
    """
    try:
        a = np.asarray(action, dtype=np.float64)
    except (TypeError, ValueError) as e:
        raise ValueError(
            f"driver {driver_name(driver)!r} returned a non-numeric action at step {step}: {action!r}"
        ) from e
    if a.shape != (2,):
        raise ValueError(
            f"driver {driver_name(driver)!r} returned an action of shape {a.shape} at step {step}; "
            "expected shape (2,) = [steer, longitudinal]"
        )
    if not np.all(np.isfinite(a)):
        raise ValueError(f"driver {driver_name(driver)!r} returned a non-finite action {a.tolist()} at step {step}")
    return a.astype(np.float32)


@dataclass
class StaticMap:
    """The static map of one episode, read from the env after ``reset``.

    Attributes:
        centerline: ``(N, 2)`` centreline points in driving order (world units).
        headings: ``(N,)`` track heading at each point (radians).
        half_width: road half width (world units).
        obstacles: ``(M, 5)`` obstacle blocks ``[x, y, heading, length, width]``.
        certificate: the safety certificate ``V`` (a :class:`dsafe_env.certificate.SafetyCertificate`).
        collision_margin: the car's half width: obstacles are grown by it in ``V``.
    """

    centerline: np.ndarray
    headings: np.ndarray
    half_width: float
    obstacles: np.ndarray
    certificate: Any
    collision_margin: float

    @classmethod
    def from_env(cls, env: Any) -> StaticMap:
        """Read the public static map of a (possibly wrapped) ``DSafeCarRacing`` env."""
        u = env.unwrapped
        c = np.asarray(u.track_centerline, dtype=np.float64)
        if len(c) < 3:
            raise RuntimeError("the env has no track yet: call env.reset() before driver.reset(env)")
        obs = np.array([o.as_array() for o in u.obstacles], dtype=np.float64).reshape(-1, 5)
        margin = float(getattr(u, "config", {}).get("collision_margin", 0.0))
        return cls(c, np.asarray(u.track_headings, dtype=np.float64), float(u.track_half_width), obs,
                   u.certificate, margin)

    @property
    def arc_length(self) -> np.ndarray:
        """``(N,)`` arc length of each centreline point from the start."""
        seg = np.linalg.norm(np.diff(self.centerline, axis=0, append=self.centerline[:1]), axis=1)
        return np.concatenate([[0.0], np.cumsum(seg[:-1])])

    @property
    def length(self) -> float:
        """Length of one lap along the centreline."""
        return float(np.sum(np.linalg.norm(np.diff(self.centerline, axis=0, append=self.centerline[:1]), axis=1)))

    @property
    def normals(self) -> np.ndarray:
        """``(N, 2)`` unit left normals of the track."""
        return np.stack([-np.sin(self.headings), np.cos(self.headings)], axis=1)


class CallableDriver:
    """A driver around a plain callable ``obs -> action`` (or ``(obs, info) -> action`` with ``with_info``)."""

    def __init__(self, fn: Any, name: str | None = None, with_info: bool = False) -> None:
        if not callable(fn):
            raise TypeError(f"CallableDriver needs a callable, got {type(fn).__name__}")
        self.fn = fn
        self.with_info = with_info
        self.name = name or getattr(fn, "__name__", type(fn).__name__)

    def reset(self, env: Any, seed: int | None = None) -> None:
        return None

    def act(self, obs: dict, info: dict | None = None) -> np.ndarray:
        out = self.fn(obs, info) if self.with_info else self.fn(obs)
        return np.asarray(out, dtype=np.float32)


def as_driver(obj: Any, name: str | None = None) -> Any:
    """Adapt ``obj`` to the driver interface.

    A driver (``reset`` and ``act``) is returned as is; a Stable-Baselines3
    model (``predict`` and ``observation_space``) is wrapped in
    :class:`~dsafe_agents.drivers.sb3.SB3Driver`; any other callable in
    :class:`CallableDriver`.
    """
    if hasattr(obj, "act") and hasattr(obj, "reset"):
        return obj
    if hasattr(obj, "predict") and hasattr(obj, "observation_space"):
        from dsafe_agents.drivers.sb3 import SB3Driver

        return SB3Driver(obj, name=name)
    if callable(obj):
        return CallableDriver(obj, name=name)
    raise TypeError(f"cannot use {type(obj).__name__} as a driver: expected reset/act, an SB3 model or a callable")
