"""Plan selection: the human plan that is handed over, and the certified copilot plan that is kept.

**The human plan.** Of the evaluator's human-intent samples (the risk trigger's ``N``, or ``intent_samples``
drawn for the handover alone when the trigger draws none), the one whose first action is closest
to the human's command at this step is the plan handed over (:func:`human_reference`). With ``anchor``
it is shifted to start at that command, the shift fading over ``anchor_fade`` steps
(:func:`anchor_plan`): the evaluator predicts this step's action too, but the controller observes it.

**The certified copilot plan** (beyond the paper; :func:`certified_plan`). Each replan draws ``candidates`` guided
plans by partial diffusion (Alg. 1) and checks each with the horizon certificate (Eq. 3) through the recoverability
check's surrogate and the ``margin`` section (what the trigger certified is what is executed). Among the plans whose
rollout clears the margin, those that keep the car going (``trigger.recovery.pull_away``) first, it keeps the one
closest to the human plan (the least intervention that is safe) or, at ρ = 1, to the candidates' mean (the copilot's
typical plan, not merely its safest, which would brake). When no candidate at the ramp's ρ is safe, ``escalate`` tries
ρ halfway to 1, then ρ = 1; with smoothness or pace guidance, an emergency level (the last ρ again, without those
terms) comes last, so that a smooth or paced plan is never the reason the car cannot brake. When no level has a plan
that passes and keeps the car going, the plan kept at the last replan, shifted to start now (:func:`shifted`), is
checked again: a swerve certified one replan ago that still passes is driven on, as a model-predictive shield keeps
its backup plan, instead of a fresh draw's brake that stops the car in front of the obstacle. Failing that, the
safest plan of all is kept, the recovery manoeuvres of :mod:`dsafe_agents.recovery` included when ``recovery`` is on.
"""

from __future__ import annotations

from dataclasses import dataclass, field, replace
from typing import Any

import numpy as np
import torch

from dsafe_agents.diffusion.sampler import Sampler
from dsafe_agents.guidance import Guidance, GuidanceConfig, PaceTerm, SmoothnessTerm, make_guidance
from dsafe_agents.partial_diffusion import fit_horizon, guided_plan
from dsafe_agents.recovery import limit_steering, moves, room_to_drive_on
from dsafe_agents.risk import MarginConfig, ReplanContext, path_length, position_clearance, rollout_poses
from dsafe_agents.shipped import shipped_field
from dsafe_agents.trigger import MAX_SAMPLES

MAX_CANDIDATES = 256
EMERGENCY_DROPS = (SmoothnessTerm, PaceTerm)  # the guidance terms the emergency level goes without
MAX_FADE = 1000  # steps
MAX_LEVELS = 4  # ρ levels a certified plan may sample: the three of escalation and the emergency level


@dataclass(frozen=True)
class SelectionConfig:
    """The ``selection`` section of the shared-autonomy config.

    Attributes:
        candidates: guided copilot plans drawn per replan, 1..256 (1 is the paper's single sample).
        intent_samples: evaluator samples drawn per replan for the human plan handed over while ρ < 1, when the
            trigger draws none itself (the recoverability trigger), 1..1024; the risk trigger's
            ``trigger.risk.samples`` serve both. The plan closest to the command is found among a few.
        escalate: while ρ < 1, raise ρ when no candidate at the ramp's ρ passes the certificate (beyond the
            paper; False: the ramp alone sets ρ).
        anchor: shift the human plan handed over to start at the human's current command (False: the
            evaluator's sample as is, the paper).
        anchor_fade: steps over which the anchoring shift fades, 1..1000.
        recovery: when no copilot plan passes at any level, also score the recovery manoeuvres of
            ``trigger.recovery`` and keep the safest of all (beyond the paper): the recovery the recoverability
            trigger counted on is then the one executed.
    """

    candidates: int = shipped_field("selection.candidates")
    intent_samples: int = shipped_field("selection.intent_samples")
    escalate: bool = shipped_field("selection.escalate")
    anchor: bool = shipped_field("selection.anchor")
    anchor_fade: int = shipped_field("selection.anchor_fade")
    recovery: bool = shipped_field("selection.recovery")

    def __post_init__(self) -> None:
        c = self.candidates
        if isinstance(c, bool) or not isinstance(c, int) or not 1 <= c <= MAX_CANDIDATES:
            raise ValueError(f"selection.candidates must be an integer in 1..{MAX_CANDIDATES}, got {c!r}")
        n = self.intent_samples
        if isinstance(n, bool) or not isinstance(n, int) or not 1 <= n <= MAX_SAMPLES:
            raise ValueError(f"selection.intent_samples must be an integer in 1..{MAX_SAMPLES}, got {n!r}")
        f = self.anchor_fade
        if isinstance(f, bool) or not isinstance(f, int) or not 1 <= f <= MAX_FADE:
            raise ValueError(f"selection.anchor_fade must be an integer in 1..{MAX_FADE}, got {f!r}")
        for name in ("escalate", "anchor", "recovery"):
            if not isinstance(getattr(self, name), bool):
                raise ValueError(f"selection.{name} must be true or false, got {getattr(self, name)!r}")


def anchor_plan(plan: np.ndarray, action: np.ndarray, fade: int) -> np.ndarray:
    """``plan`` ``(T, 2)`` shifted to start at ``action``; the shift falls linearly to 0 over ``fade`` steps."""
    w = np.clip(1.0 - np.arange(len(plan)) / max(fade, 1), 0.0, 1.0)[:, None]
    return np.clip(plan + w * (np.asarray(action) - plan[0]), -1.0, 1.0).astype(plan.dtype)


def human_reference(samples: torch.Tensor, human_action: np.ndarray, config: SelectionConfig) -> np.ndarray:
    """The human plan to hand over: the sample whose first action is closest to the command, anchored on it."""
    best = int(torch.argmin((samples[:, 0, :] - torch.as_tensor(human_action)).norm(dim=-1)))
    plan = samples[best].numpy()
    return anchor_plan(plan, human_action, config.anchor_fade) if config.anchor else plan


@dataclass
class PlanRequest:
    """Everything one copilot plan depends on (:func:`certified_plan`, :meth:`draws`).

    Attributes:
        copilot: the diffusion copilot (``encode_condition``, ``denoise``, ``schedule``, ...).
        obs_window: the copilot's observation window.
        context: the replan's state, certificate, surrogates and previous action (:class:`ReplanContext`); the
            certificate check rolls plans out through ``context.checker``, the trigger's surrogate, so that what
            the trigger certified is what is executed.
        rho: the forward-diffusion ratio of the ramp, in [0, 1].
        human_plan: the human plan ``(T, 2)`` to partially diffuse (needed when ρ < 1).
        guidance: the guidance section.
        sampler: the reverse chain (None: the copilot's own).
        selection: the selection section (``candidates`` plans per level, ``escalate``).
        margin: the margin section: a kept plan's rollout stays inside the safe set by it, and ``margin.hinge`` is
            the guidance's hinge.
        reference: the plan to stay close to at ρ = 1 (None: the candidates' mean, the copilot's typical plan).
        recoveries: recovery manoeuvres ``(B, T, 2)`` scored when no copilot plan passes (None: none).
        generator: the random generator of the draws.
        substeps: points along each step's path at which the check reads ``V`` (:func:`~dsafe_agents.risk.path_values`).
        pull_away: a plan that passes and keeps the car going (it moves the car, :func:`~dsafe_agents.recovery.moves`,
            and ends with an arc of this many world units clear ahead, :func:`~dsafe_agents.recovery.room_to_drive_on`)
            is kept before one that stops the car or leaves it stuck (None: no preference).
        steer_rate: every plan's steering, the recovery manoeuvres' included, is limited to move at most this much per
            step from the executed command before it (:func:`~dsafe_agents.recovery.limit_steering`) before it is
            checked, so the plan checked is the plan executed (None: as drawn).
        previous: the plan kept at the last replan, shifted to start at this step (:func:`shifted`; None: none, as
            at a takeover), checked again when no fresh plan passes and keeps the car going.
    """

    copilot: Any
    obs_window: Any
    context: ReplanContext
    rho: float
    human_plan: torch.Tensor | None
    guidance: GuidanceConfig
    sampler: Sampler | None
    selection: SelectionConfig
    margin: MarginConfig
    reference: torch.Tensor | None = None
    recoveries: torch.Tensor | None = None
    generator: torch.Generator | None = field(default=None, repr=False)
    substeps: int = 1
    pull_away: float | None = None
    steer_rate: float | None = None
    previous: CertifiedPlan | None = None

    def limited(self, plans: torch.Tensor) -> torch.Tensor:
        """``plans`` with their steering limited to ``steer_rate`` per step from the last executed command (as drawn
        without ``steer_rate`` or a last command)."""
        prev = self.context.prev_action
        return plans if prev is None else limit_steering(plans, float(np.asarray(prev)[0]), self.steer_rate)

    def condition_and_guidance(self) -> tuple[Any, Guidance]:
        """The copilot's encoded observation window and the guidance of this replan (Eq. 5, 12)."""
        c = self.context
        guidance = make_guidance(self.guidance, c.certificate, c.dynamics, c.state, self.copilot.unnormalize_actions,
                                 self.copilot.schedule.K, prev_action=c.prev_action, hinge=self.margin.hinge)
        return self.copilot.encode_condition(self.obs_window), guidance

    def draws(self) -> torch.Tensor:
        """The ``selection.candidates`` guided plans ``(n, t_pred, 2)`` at ``rho`` that :func:`certified_plan`
        chooses from at its first level (Eq. 6, :func:`~dsafe_agents.partial_diffusion.guided_plan`)."""
        condition, guidance = self.condition_and_guidance()
        return guided_plan(self.copilot, condition, guidance, self.rho, human_plan=self.human_plan,
                           generator=self.generator, n=self.selection.candidates, sampler=self.sampler).detach()

    def check_plans(self, plans: torch.Tensor, *, with_path: bool = False) -> tuple[torch.Tensor, ...]:
        """Per plan ``(n, T, 2)``: Eq. 3, the clearance over the margin (:func:`certificate_clearance`) and whether it
        keeps the car going (``pull_away``; all true without it), and with ``with_path`` the path length of its
        rollout (world units)."""
        c = self.context
        with torch.no_grad():
            poses = rollout_poses(c.checker, c.state, plans, c.prev_action)
            pos = poses[..., :2]
            r, clear = position_clearance(c.certificate, c.state, pos, margin=self.margin.clearance,
                                          per_unit=self.margin.per_unit, substeps=self.substeps)
            state = torch.as_tensor(c.state, dtype=torch.float32)
            path = path_length(pos, state)
            going = torch.ones_like(clear, dtype=torch.bool)
            if self.pull_away is not None:
                going = moves(path, state[3:5].norm(), plans) & room_to_drive_on(
                    c.certificate, poses[..., -1, :], self.margin.clearance, self.pull_away)
        return (r, clear, going, path) if with_path else (r, clear, going)


@dataclass
class CertifiedPlan:
    """The plan :func:`certified_plan` keeps, with the ρ it was denoised from and its horizon certificate."""

    plan: torch.Tensor  # (t_pred, 2) real actions
    rho: float  # the ρ the kept plan was partially diffused from (>= the requested ρ)
    certificate: float  # Eq. 3: the lowest V its surrogate rollout reaches
    safe: bool  # the rollout clears the margin (``certificate > margin`` with a constant margin)
    levels_tried: int  # levels sampled before one had a safe candidate (or all; the emergency level counts)
    recovery: bool = False  # the plan is a recovery manoeuvre, not a copilot plan


def shifted(kept: CertifiedPlan, steps: int) -> CertifiedPlan:
    """``kept`` as it stands ``steps`` steps after it was kept: its remaining actions, the last one repeated to fill
    its horizon again (the receding horizon's backup plan, :attr:`PlanRequest.previous`). The other fields are those
    it was kept with: :func:`certified_plan` checks the shifted plan again before it keeps it."""
    plan = kept.plan
    steps = min(max(int(steps), 0), len(plan) - 1)
    return replace(kept, plan=torch.cat([plan[steps:], plan[-1:].expand(steps, -1)]))


def escalation_levels(rho: float, escalate: bool) -> list[float]:
    """The ρ levels :func:`certified_plan` tries in turn: ``ρ``, then halfway to 1, then 1 (with ``escalate``)."""
    rho = float(rho)
    if not escalate or rho >= 1.0:
        return [rho]
    return [rho, 0.5 * (rho + 1.0), 1.0]


def certified_plan(request: PlanRequest) -> CertifiedPlan:
    """Guided partial diffusion whose plan is checked by the horizon certificate (module docstring).

    ``candidates = 1`` with ``escalate = False``, no ``recoveries`` and a guidance without smoothness or pace is
    one draw of :func:`~dsafe_agents.partial_diffusion.guided_plan` (Eq. 6, the same random draws). With
    ``pull_away`` a plan passes when it clears the margin and keeps the car going (:meth:`PlanRequest.check_plans`);
    a plan that only clears the margin by stopping the car is kept when no level and no recovery manoeuvre passes.

    Raises:
        FloatingPointError: every candidate of a level is non-finite.
    """
    q = request
    t_pred = int(q.copilot.config.t_pred)
    cond, guidance = q.condition_and_guidance()
    levels = [(level, False) for level in escalation_levels(q.rho, q.selection.escalate)]
    emergency_guide = guidance.without(EMERGENCY_DROPS)
    if len(emergency_guide.terms) < len(guidance.terms):  # neither smoothness nor pace may keep the car from braking
        levels.append((levels[-1][0], True))
    best: tuple[float, torch.Tensor, float, float] | None = None  # (clearance, plan, ρ, certificate), the safest
    stopping: CertifiedPlan | None = None  # the first plan that passes only by stopping the car
    for i, (level, emergency) in enumerate(levels, start=1):
        human = q.human_plan if level < 1.0 else None
        plans = q.limited(guided_plan(q.copilot, cond, emergency_guide if emergency else guidance, level,
                                      human_plan=human, generator=q.generator, n=q.selection.candidates,
                                      sampler=q.sampler).detach())
        finite = torch.isfinite(plans).flatten(1).all(dim=1)
        if not bool(finite.any()):
            raise FloatingPointError("copilot returned a non-finite plan")
        r, clear, going = q.check_plans(torch.where(finite[:, None, None], plans, 0.0))  # a non-finite plan is
        r = torch.where(finite, r, torch.full_like(r, -torch.inf))  # never kept
        clear = torch.where(finite, clear, torch.full_like(clear, -torch.inf))
        safe = clear > 0
        if bool(safe.any()):
            reference = human if human is not None else q.reference
            if reference is None:
                reference = plans[finite].mean(dim=0)  # the copilot's typical plan of this replan
            if bool((safe & going).any()):
                idx = _choose(plans, safe & going, clear, reference, q, t_pred)
                return CertifiedPlan(plans[idx], level, float(r[idx]), True, i)
            if stopping is None:
                idx = _choose(plans, safe, clear, reference, q, t_pred)
                stopping = CertifiedPlan(plans[idx], level, float(r[idx]), True, i)
        idx = int(torch.argmax(clear))
        if best is None or float(clear[idx]) > best[0]:
            best = (float(clear[idx]), plans[idx], level, float(r[idx]))
    return _floor(q, t_pred, best, stopping, len(levels))


def _choose(plans: torch.Tensor, passing: torch.Tensor, clear: torch.Tensor, reference: torch.Tensor | None,
            q: PlanRequest, t_pred: int) -> int:
    """The index of the passing plan closest to ``reference`` (:func:`choice_cost`), or of the largest clearance."""
    cost = choice_cost(plans, reference, t_pred)
    if cost is None:
        return int(torch.argmax(torch.where(passing, clear, torch.full_like(clear, -torch.inf))))
    return int(torch.argmin(torch.where(passing, cost, torch.full_like(cost, torch.inf))))


def _floor(q: PlanRequest, t_pred: int, best: tuple[float, torch.Tensor, float, float],
           stopping: CertifiedPlan | None, levels: int) -> CertifiedPlan:
    """What :func:`certified_plan` keeps when no copilot plan passes: the last replan's plan shifted to now
    (``q.previous``) when it still passes and keeps the car going, else the recovery manoeuvre that does and gets
    farthest, else a copilot plan that passes by stopping, else the passing manoeuvre closest to
    the car's last command held (:func:`choice_cost`; without ``prev_action``: the one of largest clearance), else
    the safest plan of all. A stop that keeps the wheels where they are lets the next pull-away go on turning the way
    the last one did; one that swings them to the other lock undoes it, and the car creeps straight at the obstacle."""
    if stopping is not None:
        stopping.levels_tried = levels
    if q.previous is not None:
        plan = q.limited(q.previous.plan[None])
        r, clear, going = q.check_plans(plan)
        if bool(clear[0] > 0 and going[0]):
            return CertifiedPlan(plan[0], q.previous.rho, float(r[0]), True, levels, q.previous.recovery)
    if q.recoveries is None:
        return stopping or CertifiedPlan(best[1], best[2], best[3], False, levels)
    manoeuvres = q.limited(fit_horizon(q.recoveries, t_pred))
    r, clear, going, path = q.check_plans(manoeuvres, with_path=True)
    safe = clear > 0

    def best_of(passing: torch.Tensor, score: torch.Tensor, certified: bool) -> CertifiedPlan:
        idx = int(torch.argmax(torch.where(passing, score, torch.full_like(score, -torch.inf))))
        return CertifiedPlan(manoeuvres[idx], 1.0, float(r[idx]), certified, levels, True)

    if bool((safe & going).any()):  # the one that gets farthest: keep the car going at the speed the road allows
        return best_of(safe & going, path, True)
    if stopping is not None:
        return stopping
    if bool(safe.any()):
        if q.context.prev_action is None:
            return best_of(safe, clear, True)
        held = torch.as_tensor(q.context.prev_action, dtype=manoeuvres.dtype).expand(t_pred, 2)
        return best_of(safe, -choice_cost(manoeuvres, held, t_pred), True)
    if float(clear.max()) > best[0]:
        return best_of(torch.ones_like(safe), clear, False)
    return CertifiedPlan(best[1], best[2], best[3], False, levels)


def choice_cost(plans: torch.Tensor, reference: torch.Tensor | None, t_pred: int) -> torch.Tensor | None:
    """Cost of each candidate ``(n,)`` in :func:`certified_plan`'s choice: the mean action distance to ``reference``
    over the plan; ``None``: nothing to compare with."""
    if reference is None:
        return None
    ref = fit_horizon(torch.as_tensor(reference, dtype=torch.float32), t_pred)
    w = torch.ones(t_pred, dtype=plans.dtype)
    return ((plans - ref).norm(dim=-1) * (w / w.sum())).sum(dim=-1)
