"""Handover metrics of the paper (Sec. IV-A, Eq. 15-16, Table III).

The handover window runs from the step at which assistance is triggered to
the step at which ρ first reaches 1 (full takeover), both included. A
handover is *successful* when the car stays in the safe set, ``V(p_t) > 0``,
for every step of that window; a failed one counts as a *collision* if the
car touched an obstacle in the window and as *off-road* otherwise, so
Success + Off-road + Collision = 100 % as in Table III.

Two choices make the methods comparable. (i) The window lasts at least
``min_length`` steps (the nominal length of the ρ ramp): a hard switch reaches
ρ = 1 at the trigger itself, and a one-step window would hide both its jerk
and what happens right after it. (ii) Jerk also counts the step from the last
human-driven action into the window (``lead_in``), which is where a hard
switch jumps. The benchmark also records both metrics over the window as the
paper writes it (``min_length=1``: a hard switch's window is its switch step,
so its jerk is the one jump); ``evaluation.benchmark.paper_window_table``
shows the two side by side.

Smoothness is the mean absolute jerk of the executed actions over the window
(Eq. 15); fidelity is minus the mean distance between the executed action and
the human's commanded action at the same step (Eq. 16): the human-intent
plan that the executed plan is compared with is what the human actually
asked for, step by step.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


def jerk(actions: np.ndarray) -> float:
    """Eq. 15: ``1/(T_h - 1) Σ_t ||a_{t+1} - a_t||`` over a window of executed actions ``(T_h, 2)``."""
    a = np.asarray(actions, dtype=np.float64)
    if a.ndim != 2 or a.shape[0] < 2:
        raise ValueError(f"jerk needs a window of at least 2 actions (T_h, 2), got shape {a.shape}")
    return float(np.linalg.norm(np.diff(a, axis=0), axis=1).mean())


def fidelity(executed: np.ndarray, human: np.ndarray) -> float:
    """Eq. 16: ``-1/T_h Σ_t ||a^R_t - a^H_t||`` (closer to 0 keeps more of the human's intent)."""
    e, h = np.asarray(executed, dtype=np.float64), np.asarray(human, dtype=np.float64)
    if e.shape != h.shape or e.ndim != 2 or len(e) == 0:
        raise ValueError(f"fidelity needs two windows of the same shape (T_h, 2), got {e.shape} and {h.shape}")
    return float(-np.linalg.norm(e - h, axis=1).mean())


@dataclass
class HandoverOutcome:
    """Metrics of one handover window."""

    start: int  # step index of the trigger
    end: int  # step index at which ρ first reached 1 (inclusive)
    success: bool
    failure: str | None  # None, "collision" or "off_road"
    jerk: float
    fidelity: float

    @property
    def length(self) -> int:
        return self.end - self.start + 1


def handover_window(triggered: np.ndarray, rho: np.ndarray, min_length: int = 1) -> tuple[int, int] | None:
    """``(start, end)`` of the first handover: the first trigger to the first step with ρ = 1 after it.

    The window is stretched to at least ``min_length`` steps; it is cut at the last step of the episode
    (also when ρ never reaches 1).
    """
    trig = np.flatnonzero(np.asarray(triggered, dtype=bool))
    if len(trig) == 0:
        return None
    start = int(trig[0])
    full = np.flatnonzero(np.asarray(rho[start:], dtype=np.float64) >= 1.0 - 1e-9)
    end = start + int(full[0]) if len(full) else len(rho) - 1
    return start, min(max(end, start + min_length - 1), len(rho) - 1)


def handover_outcome(
    triggered: np.ndarray,
    rho: np.ndarray,
    sdf: np.ndarray,
    collision: np.ndarray,
    executed: np.ndarray,
    human: np.ndarray,
    min_length: int = 1,
    lead_in: int = 1,
) -> HandoverOutcome | None:
    """Metrics of the first handover of an episode trace (per-step arrays), or None if none was triggered.

    ``sdf[t]`` is ``V`` at the car after step ``t``'s action, ``collision[t]`` whether that step touched an
    obstacle, ``executed[t]`` / ``human[t]`` the applied and the commanded action of step ``t``. Jerk
    includes the ``lead_in`` steps before the window.
    """
    win = handover_window(triggered, rho, min_length)
    if win is None:
        return None
    s, e = win
    sl = slice(s, e + 1)
    unsafe = np.asarray(sdf[sl]) <= 0
    hit = bool(np.any(np.asarray(collision[sl], dtype=bool)))
    success = not (unsafe.any() or hit)
    failure = None if success else ("collision" if hit else "off_road")
    ex = np.asarray(executed[sl])
    ex_jerk = np.asarray(executed[max(0, s - lead_in): e + 1])
    jk = jerk(ex_jerk) if len(ex_jerk) >= 2 else 0.0
    return HandoverOutcome(s, e, success, failure, jk, fidelity(ex, np.asarray(human[sl])))
