"""Input checks shared by the envs (and the shared-autonomy wrapper, whose actions follow the same contract)."""

from __future__ import annotations

from typing import Any

import numpy as np


def check_action(action: Any, what: str = "action") -> np.ndarray:
    """``[steer, longitudinal]`` as float64 clipped to [-1, 1]; ValueError for a wrong shape or a non-finite value."""
    a = np.asarray(action, dtype=np.float64)
    if a.shape != (2,):
        raise ValueError(f"{what} must have shape (2,) = [steer, longitudinal], got shape {a.shape}")
    if not np.all(np.isfinite(a)):
        raise ValueError(f"{what} must be finite, got {a.tolist()}")
    return np.clip(a, -1.0, 1.0)


def check_env_kwargs(
    env_name: str, kwargs: dict[str, Any], defaults: dict[str, Any], render_mode: str | None, render_modes: list[str]
) -> dict[str, Any]:
    """The defaults updated with ``kwargs``; ValueError naming an unknown argument or render mode."""
    unknown = sorted(set(kwargs) - set(defaults))
    if unknown:
        raise ValueError(f"unknown argument(s) {unknown} for {env_name}; expected some of {sorted(defaults)}")
    if render_mode is not None and render_mode not in render_modes:
        raise ValueError(f"render_mode must be one of {render_modes} or None, got {render_mode!r}")
    return {**defaults, **kwargs}
