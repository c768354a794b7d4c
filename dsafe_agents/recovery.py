"""Recovery: whether a certified way out still exists after the human's next steps (beyond the paper).

In the manner of model-predictive shielding (Bastani et al. 2021; Banerjee et al. 2024), a state is *recoverable*
when some plan of a small family of recovery manoeuvres, rolled out from it through the surrogate, keeps the car at
least ``margin`` world units inside the safe set for the whole manoeuvre (Eq. 3 with a margin for the surrogate's
error). The manoeuvres are open-loop: a constant steering command held throughout, with a constant longitudinal
command or a two-phase one, e.g. throttle for a few steps and then braking, which pulls a stopped car away
(:func:`recovery_plans`). With ``pull_away`` a manoeuvre counts only when it leaves the car room to drive on
(:func:`room_to_drive_on`): braking to a stop just in front of an obstacle, where the car cannot steer round it
without reversing, is no recovery. The trigger then fires while the car can still swerve past the obstacle or stop
far enough before it, and the takeover does not park the car in front of it.

:func:`steps_to_unrecoverable` asks it after the human's hypothesised next steps: holding the current
command for ``0, 1, .., L`` steps (the human keeps doing what they do, as in a lapse), then the best
recovery manoeuvre. The first number of held steps after which no manoeuvre is certified, or after which
the held steps themselves leave the safe set, is the time to the last safe moment to intervene. The
recoverability trigger (:mod:`dsafe_agents.trigger`) fires when it is within its lookahead, and the
certified plan selection (:mod:`~dsafe_agents.controller.selection`) falls back on the best manoeuvre
when no copilot plan passes, so that the recovery the trigger counted on is also the one executed.
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np
import torch

from dsafe_agents.risk import MarginConfig, path_values
from dsafe_env.kinematics import BicycleParams

MOVING_SPEED = 1.0  # world units/s: below this the car stands still (the benchmark's stall speed)
MIN_PROGRESS = 1.0  # world units a plan must move the car to count as keeping it going
TURN_RADIUS = BicycleParams().wheelbase / math.tan(BicycleParams().steer_limit)  # CarRacing's at full lock, ~7.7
PULL_AWAY_CURVATURES = (-1.0, -0.5, 0.0, 0.5, 1.0)  # fractions of the full-lock curvature of the pull-away arcs
PULL_AWAY_POINTS = 6  # points along each pull-away arc at which V is read


def recovery_plans(horizon: int, steers: tuple[float, ...], longitudinals: tuple[float, ...],
                   phased: tuple[tuple[float, int, float], ...] = ()) -> torch.Tensor:
    """The manoeuvre family ``(B, horizon, 2)``: each steering command of ``steers`` held ``horizon`` steps with each
    command of ``longitudinals`` held throughout, then with each two-phase longitudinal profile ``(first, steps,
    then)`` of ``phased``: ``first`` for ``steps`` steps, ``then`` after them (throttle and then braking pulls a
    stopped car away and still ends certified). Ordered by longitudinal profile (the phased ones last), then steer."""
    horizon = int(horizon)
    profiles = [torch.full((horizon,), float(v)) for v in longitudinals]
    for first, steps, then in phased:
        lon = torch.full((horizon,), float(then))
        lon[:min(int(steps), horizon)] = float(first)
        profiles.append(lon)
    plans = [torch.stack([torch.full((horizon,), float(s)), lon], dim=-1) for lon in profiles for s in steers]
    return torch.stack(plans).float().contiguous()


def limit_steering(plans: torch.Tensor, start: Any, max_step: float | None, *,
                   free: torch.Tensor | None = None) -> torch.Tensor:
    """``plans`` ``(..., T, 2)`` with each step's steering moved at most ``max_step`` from the step before, starting
    from the steering ``start`` (a scalar or ``(...)``) of the step before the first; the longitudinal commands are
    kept. Steps where ``free`` ``(..., T)`` is true keep their steering and are what the next step starts from (the
    human's held commands). ``max_step=None`` returns ``plans`` unchanged.

    CarRacing turns its front wheels towards the commanded angle at a bounded rate, so a command that jumps from one
    lock to the other is not executed faster than a steering ramp, and it is the jerk that makes a takeover abrupt.
    """
    if max_step is None:
        return plans
    steer = plans[..., 0]
    prev = torch.as_tensor(start, dtype=plans.dtype).expand(steer.shape[:-1])
    out = []
    for k in range(steer.shape[-1]):
        s = torch.clamp(steer[..., k], prev - max_step, prev + max_step)
        if free is not None:
            s = torch.where(free[..., k], steer[..., k], s)
        out.append(s)
        prev = s
    return torch.stack([torch.stack(out, dim=-1), plans[..., 1]], dim=-1)


def room_to_drive_on(certificate: Any, poses: torch.Tensor, margin: float, length: float) -> torch.Tensor:
    """Whether a car at each pose ``(..., 3)`` ``[x, y, theta]`` can pull away: some arc of ``length`` world units
    ahead of it, from a full turn to either side (CarRacing's turning circle, :data:`TURN_RADIUS`) to straight
    on (:data:`PULL_AWAY_CURVATURES`), keeps ``V > margin`` at :data:`PULL_AWAY_POINTS` points along it. A car stopped
    just in front of an obstacle, where it cannot steer round it without reversing, has no such arc: it is stuck."""
    kappa = torch.tensor(PULL_AWAY_CURVATURES, dtype=poses.dtype) / TURN_RADIUS  # (C,)
    s = torch.linspace(length / PULL_AWAY_POINTS, length, PULL_AWAY_POINTS, dtype=poses.dtype)  # (S,)
    x, y, th = (poses[..., i, None, None] for i in range(3))
    turn = kappa[:, None] * s[None, :]  # (C, S): the heading change along each arc
    safe_k = torch.where(kappa == 0, torch.ones_like(kappa), kappa)[:, None]
    straight = (kappa == 0)[:, None]
    dx = torch.where(straight, s * torch.cos(th), (torch.sin(th + turn) - torch.sin(th)) / safe_k)
    dy = torch.where(straight, s * torch.sin(th), (torch.cos(th) - torch.cos(th + turn)) / safe_k)
    v = certificate.value_torch(torch.stack([x + dx, y + dy], dim=-1))  # (..., C, S)
    return (v > margin).all(dim=-1).any(dim=-1)


def moves(path: torch.Tensor, start_speed: Any, plans: torch.Tensor) -> torch.Tensor:
    """Whether each rollout of ``plans`` ``(..., T, 2)`` moves the car: its ``path`` (``(...,)`` world units,
    :func:`~dsafe_agents.risk.path_length`) is at least :data:`MIN_PROGRESS`. A car standing still (``start_speed``
    below :data:`MOVING_SPEED`) moves only under throttle: a plan without any does not move it, whatever the
    surrogate says (the learned surrogate has seen few stand-stills and lets a coasting car roll on)."""
    moving = path >= MIN_PROGRESS
    if float(start_speed) < MOVING_SPEED:
        moving &= (plans[..., 1] > 0).any(dim=-1)
    return moving


def held_then_recover(actions: Any, recoveries: torch.Tensor, max_held: int) -> torch.Tensor:
    """Plans ``(R, max_held + 1, B, max_held + T, 2)``: each command of ``actions`` ``(R, 2)`` held ``l`` steps
    (index ``l``), then manoeuvre ``b``; the steps after the manoeuvre repeat its last action (not scored)."""
    a = torch.as_tensor(actions, dtype=torch.float32).reshape(-1, 1, 1, 1, 2)
    b, t, _ = recoveries.shape
    n = int(max_held)
    steps = torch.arange(n + t).reshape(1, 1, -1)
    held = torch.arange(n + 1).reshape(-1, 1, 1)
    idx = (steps - held).clamp(0, t - 1)  # (n + 1, 1, n + t): the manoeuvre step each plan step runs
    manoeuvre = recoveries[torch.arange(b).reshape(1, -1, 1), idx]  # (n + 1, B, n + t, 2)
    is_held = (steps < held).unsqueeze(-1)  # (n + 1, 1, n + t, 1)
    return torch.where(is_held, a, manoeuvre.unsqueeze(0))


def steps_to_unrecoverable(
    certificate: Any, dynamics: Any, states: Any, actions: Any, recoveries: torch.Tensor, *, max_held: int,
    margin: MarginConfig, prev_actions: Any = None, substeps: int = 1, pull_away: float | None = None,
    steer_rate: float | None = None,
) -> np.ndarray:
    """For each of ``R`` situations, the fewest held steps of its command after which no recovery manoeuvre is
    certified; -1 where every number of held steps up to ``max_held`` leaves one.

    ``states`` ``(R, 5)``, ``actions`` and ``prev_actions`` ``(R, 2)`` (or a single situation without the R axis). 0
    means the state is already unrecoverable. Held steps must keep ``V > 0``; a manoeuvre must keep ``V`` above the
    ``margin`` section's margin over its whole horizon (:meth:`MarginConfig.along`: it grows with the path covered
    from the start up to ``margin.clearance``). ``substeps`` > 1 reads ``V`` at that many points along each step's
    path and keeps the lowest (:func:`path_values`). With ``pull_away`` only the manoeuvres that end with room to
    drive on count (:func:`room_to_drive_on`: an arc of that many world units ahead of the end pose clear by
    ``margin.clearance``). With ``steer_rate`` each manoeuvre's steering moves at most that much per step from the
    command before it (:func:`limit_steering`; the executed one, ``prev_actions``, when nothing is held). Returns an
    int array ``(R,)``.
    """
    states = torch.as_tensor(states, dtype=torch.float32).reshape(-1, 5)
    r = states.shape[0]
    plans = held_then_recover(actions, recoveries, max_held)  # (R, n, B, total, 2)
    _, n, b, total, _ = plans.shape
    prev = None if prev_actions is None else torch.as_tensor(prev_actions, dtype=torch.float32).reshape(r, 1, 1, 2)
    if steer_rate is not None:
        before = torch.as_tensor(actions, dtype=torch.float32).reshape(r, 1, 1, 2) if prev is None else prev
        start = before[..., 0].expand(r, n, b)
        held = (torch.arange(total)[None, :] < torch.arange(n)[:, None]).reshape(1, n, 1, total)
        plans = limit_steering(plans, start, steer_rate, free=held.expand(r, n, b, total))
    with torch.no_grad():
        poses = dynamics.rollout(states.reshape(r, 1, 1, 5), plans, prev)
        pos = poses[..., :2]
        v = path_values(certificate, states[:, :2].reshape(r, 1, 1, 1, 2), pos, substeps)  # (R, n, B, total)
        m = margin.along(pos, states[:, :2].reshape(r, 1, 1, 2))
    t = recoveries.shape[1]
    steps = torch.arange(total)
    held = torch.arange(n)[:, None]
    in_held = (steps[None, :] < held)[None, :, None, :]
    in_recovery = ((steps[None, :] >= held) & (steps[None, :] < held + t))[None, :, None, :]
    held_safe = torch.where(in_held, v > 0, torch.ones_like(v, dtype=torch.bool)).all(-1)[..., 0]  # (R, n)
    recovery_safe = torch.where(in_recovery, v > m, torch.ones_like(v, dtype=torch.bool)).all(-1)  # (R, n, B)
    if pull_away is not None:
        end = poses[:, torch.arange(n), :, torch.arange(n) + t - 1]  # (n, R, B, 3): each manoeuvre's last pose
        recovery_safe &= room_to_drive_on(certificate, end, margin.clearance, pull_away).permute(1, 0, 2)
    recovery_safe = recovery_safe.any(-1)
    bad = ~(held_safe & recovery_safe)  # (R, n)
    first = torch.where(bad.any(-1), bad.float().argmax(-1), torch.full((r,), -1))
    return first.numpy().astype(np.int64)
