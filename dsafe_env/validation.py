"""Input checks shared by the envs (and the shared-autonomy wrapper, whose actions follow the same contract).

Every argument of an env has an :class:`Allowed` object that checks a value and says in words what
it accepts; :func:`check_env_kwargs` applies them before the env allocates anything.
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any, Protocol

import numpy as np

# dtype kinds an action may have: signed / unsigned integers and real floats (not bool, complex, str, object)
_NUMERIC_KINDS = "iuf"


def check_action(action: Any, what: str = "action") -> np.ndarray:
    """``[steer, longitudinal]`` as float64 clipped to [-1, 1].

    ValueError naming ``what`` and the value for a non-numeric action (a dict, a string, an object, a
    bool or a complex number), a wrong shape or a non-finite value.
    """
    try:
        raw = np.asarray(action)
    except (TypeError, ValueError) as e:  # ragged sequences
        raise ValueError(f"{what} must be a real numeric array [steer, longitudinal], got {action!r}") from e
    if raw.dtype.kind not in _NUMERIC_KINDS:
        raise ValueError(
            f"{what} must be a real numeric array [steer, longitudinal], got {action!r} (dtype {raw.dtype})"
        )
    a = raw.astype(np.float64)
    if a.shape != (2,):
        raise ValueError(f"{what} must have shape (2,) = [steer, longitudinal], got shape {a.shape}: {action!r}")
    if not np.all(np.isfinite(a)):
        raise ValueError(f"{what} must be finite, got {a.tolist()}")
    return np.clip(a, -1.0, 1.0)


# ------------------------------------------------------------------ argument ranges
class Allowed(Protocol):
    """What one env argument accepts."""

    def accepts(self, value: Any) -> bool: ...

    def describe(self) -> str: ...


def _fmt(x: float) -> str:
    return "inf" if math.isinf(x) else f"{x:g}"


@dataclass(frozen=True)
class Interval:
    """A real number (or an integer) in an interval; ``none_ok`` also allows ``None``.

    ``low_open`` / ``high_open`` exclude the end; an infinite end is written as ``>= low`` / ``<= high``.
    """

    low: float
    high: float = math.inf
    integer: bool = False
    low_open: bool = False
    high_open: bool = False
    none_ok: bool = False

    def accepts(self, value: Any) -> bool:
        if value is None:
            return self.none_ok
        if isinstance(value, (bool, np.bool_)):
            return False
        if isinstance(value, (int, np.integer)):
            pass  # an int is finite (and math.isfinite overflows on a huge one)
        elif self.integer or not isinstance(value, (float, np.floating)) or not math.isfinite(value):
            return False
        above = value > self.low if self.low_open else value >= self.low
        below = value < self.high if self.high_open else value <= self.high
        return bool(above and below)

    def describe(self) -> str:
        kind = "an integer" if self.integer else "a number"
        if math.isinf(self.high):
            rng = f"{'>' if self.low_open else '>='} {_fmt(self.low)}"
        else:
            rng = (f"in {'(' if self.low_open else '['}{_fmt(self.low)}, "
                   f"{_fmt(self.high)}{')' if self.high_open else ']'}")
        return f"{'None or ' if self.none_ok else ''}{kind} {rng}"


@dataclass(frozen=True)
class Flag:
    """``True`` or ``False``."""

    def accepts(self, value: Any) -> bool:
        return isinstance(value, (bool, np.bool_))

    def describe(self) -> str:
        return "a bool"


@dataclass(frozen=True)
class InstanceOf:
    """An instance of one of ``types``, described as ``text`` (the env checks the content)."""

    types: tuple[type, ...]
    text: str

    def accepts(self, value: Any) -> bool:
        return isinstance(value, self.types)

    def describe(self) -> str:
        return self.text


def check_env_kwargs(
    env_name: str,
    kwargs: dict[str, Any],
    defaults: dict[str, Any],
    render_mode: str | None,
    render_modes: list[str],
    *,
    ranges: Mapping[str, Allowed] | None = None,
) -> dict[str, Any]:
    """The defaults updated with ``kwargs``.

    ValueError naming an unknown argument or render mode, or an argument outside its range in
    ``ranges`` (its name, its value and the range).
    """
    unknown = sorted(set(kwargs) - set(defaults))
    if unknown:
        raise ValueError(f"unknown argument(s) {unknown} for {env_name}; expected some of {sorted(defaults)}")
    if render_mode is not None and render_mode not in render_modes:
        raise ValueError(f"render_mode must be one of {render_modes} or None, got {render_mode!r}")
    cfg = {**defaults, **kwargs}
    for name, allowed in (ranges or {}).items():
        if not allowed.accepts(cfg[name]):
            raise ValueError(f"{env_name}: {name}={cfg[name]!r} is out of range; expected {allowed.describe()}")
    return cfg


def check_reset_options(env_name: str, options: Any, supported: Mapping[str, str]) -> dict[str, Any]:
    """``options`` as a dict; ValueError for a non-dict or for keys not in ``supported`` (name -> meaning)."""
    if options is None:
        return {}
    if not isinstance(options, Mapping):
        raise ValueError(f"{env_name}.reset(options=...) must be a dict or None, got {options!r}")
    unknown = sorted(map(str, set(options) - set(supported)))
    if unknown:
        known = ", ".join(f"{k!r} ({v})" for k, v in supported.items()) or "none"
        raise ValueError(f"unknown reset option(s) {unknown} for {env_name}; supported options: {known}")
    return dict(options)


def _is_real(v: Any) -> bool:
    """A real number, not a bool."""
    return isinstance(v, (int, float, np.integer, np.floating)) and not isinstance(v, (bool, np.bool_))


def check_start_pose(env_name: str, pose: Any, bound: float) -> np.ndarray:
    """``pose`` as float64 ``[x, y, theta]``.

    ValueError naming the value unless it is a list, tuple or array of three finite real numbers with
    ``|x|, |y| <= bound`` (the playfield's half size, world units); ``theta`` (radians) may be any finite angle.
    """
    expected = (f"expected [x, y, theta]: a list, tuple or array of three finite numbers, x and y inside the "
                f"playfield [-{_fmt(bound)}, {_fmt(bound)}]")
    values = list(pose) if isinstance(pose, (list, tuple)) else []
    if isinstance(pose, np.ndarray) and pose.ndim == 1:
        values = pose.tolist()
    if len(values) != 3 or not all(map(_is_real, values)):
        raise ValueError(f"{env_name}: start_pose={pose!r} is invalid; {expected}")
    p = np.array(values, dtype=np.float64)
    if not np.all(np.isfinite(p)) or np.any(np.abs(p[:2]) > bound):
        raise ValueError(f"{env_name}: start_pose={pose!r} is out of range; {expected}")
    return p
