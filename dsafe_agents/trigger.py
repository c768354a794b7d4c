"""Triggers: when assistance should start (paper Sec. II-A, Eq. 3-4).

A trigger looks at one replanning instant, a :class:`Situation` (the state, the human's command, the
evaluator's human-intent samples, the certificate and the surrogate), and returns a
:class:`TriggerResult`: a risk score in [0, 1] and whether assistance should fire. It may keep state
between replans (persistence); :meth:`Trigger.reset` clears it at the start of an episode.

The same objects decide at run time and in calibration: ``dsafe calibrate-trigger`` drives the validation
drives in closed loop through the controller (:mod:`dsafe_agents.evaluation.trigger_calibration`).

:class:`RiskTrigger` is the paper's: the risk score of Eq. 4 over the evaluator's ``N`` samples, each
scored by its horizon certificate (Eq. 3), fires when it exceeds ``η``. ``TriggerConfig.paper()`` and
``MarginConfig(risk=0)`` are the paper's setting of it. Both triggers read the ``margin`` section
(:class:`~dsafe_agents.risk.MarginConfig`) that the plan selection reads too.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any, ClassVar, Protocol

import numpy as np
import torch

from dsafe_agents.recovery import recovery_plans, steps_to_unrecoverable
from dsafe_agents.risk import MarginConfig, ReplanContext, RiskAssessment, assess_risk
from dsafe_agents.shipped import shipped_field

MAX_SAMPLES = 1024  # evaluator samples per replan (memory: samples × t_pred × 2 floats, plus rollouts)
MAX_DISTANCE = 100.0  # world units; the tracks are about 13 units wide
MAX_HORIZON = 1000  # steps; the evaluator's own t_pred bounds it further
MAX_LOOKAHEAD = 100  # steps (10 s)
MAX_STEER_STEP = 2.0  # steering spans [-1, 1]: a larger step per step limits nothing
MAX_MANOEUVRES = 32  # steering (and longitudinal) values of the recovery manoeuvres


@dataclass
class Situation:
    """What a trigger sees at one replanning instant.

    Attributes:
        step: step index in the episode (10 Hz).
        context: the replan's state, certificate, surrogates and previous action (:class:`ReplanContext`).
        human_action: the human's command at this step.
        intent: ``(N, T, 2)`` human-intent samples of the evaluator (Eq. 1), or None if not drawn.
        assisting: whether the copilot holds authority now (any phase but ``human``): the hand-back is being judged.
    """

    step: int
    context: ReplanContext
    human_action: np.ndarray
    intent: torch.Tensor | None = None
    assisting: bool = False


@dataclass
class TriggerResult:
    """A trigger's verdict at one replan: its risk score, whether to fire, and the details behind it."""

    score: float
    fire: bool
    assessment: RiskAssessment | None = None


class Trigger(Protocol):
    """The trigger protocol (module docstring)."""

    needs_intent: bool  # whether ``assess`` reads ``Situation.intent`` (the controller then samples the evaluator)

    def reset(self) -> None:
        """Forget everything of the previous episode."""
        ...

    def check_models(self, evaluator: Any) -> None:
        """ValueError when the trigger's settings do not fit the evaluator (e.g. a horizon beyond its plans)."""
        ...

    def assess(self, situation: Situation) -> TriggerResult:
        """Score one replanning instant and decide whether assistance should start."""
        ...


@dataclass(frozen=True)
class RiskSettings:
    """The ``trigger.risk`` section: the paper's risk trigger (Eq. 3-4).

    Attributes:
        threshold: η in (0, 1): fire when the risk score exceeds it (the paper 0.5).
        horizon: steps of each human-intent plan that Eq. 3 scores, >= 1 and at most the evaluator's t_pred;
            ``None`` is the whole plan (the paper's t_pred = 30).
        inaction: also score the human's current command held over the horizon; unsafe gives score 1
            (beyond the paper).
        samples: N evaluator samples per replan (1..1024; the paper 15): the risk score's, and the ones the
            human plan handed over is chosen from. A plan counts as unsafe when its horizon certificate is at most
            ``margin.risk``.
    """

    threshold: float = shipped_field("trigger.risk.threshold")
    horizon: int | None = shipped_field("trigger.risk.horizon")
    inaction: bool = shipped_field("trigger.risk.inaction")
    samples: int = shipped_field("trigger.risk.samples")

    def __post_init__(self) -> None:
        if not 0 < self.threshold < 1:
            raise ValueError(f"trigger.risk.threshold (eta) must be in (0, 1), got {self.threshold!r}")
        if self.horizon is not None:
            _check_int("trigger.risk.horizon", self.horizon, 1, MAX_HORIZON)
        _check_bool("trigger.risk.inaction", self.inaction)
        _check_int("trigger.risk.samples", self.samples, 1, MAX_SAMPLES)


@dataclass(frozen=True)
class RecoverySettings:
    """The ``trigger.recovery`` section: the recoverability trigger and its manoeuvres (:mod:`dsafe_agents.recovery`).

    Attributes:
        lookahead: fire when holding the human's command for at most this many steps leaves no certified
            recovery manoeuvre (0..100 steps of 0.1 s; 0 fires only when the state is already unrecoverable). A
            manoeuvre is certified when its rollout stays inside the safe set by the ``margin`` section's margin.
        substeps: points along each step's path at which ``V`` is read (1..20; 1: the 10 Hz positions only,
            :func:`~dsafe_agents.recovery.path_values`).
        surrogate: the learned surrogate the manoeuvres are rolled out through
            (:mod:`dsafe_agents.learned_surrogate`): a file shipped in ``dsafe_agents/defaults`` or a path;
            None rolls them out through ``F_hat``.
        horizon: steps of each manoeuvre (1..100).
        steers: the manoeuvres' constant steering commands, each in [-1, 1].
        longitudinals: their constant longitudinal commands, each in [-1, 1] (-1: full brake).
        phased: two-phase longitudinal profiles ``[first, steps, then]``, each tried with every steering command:
            ``first`` (in [-1, 1]) for ``steps`` (0..100) steps, ``then`` after them (empty: none). Throttle for a
            few steps and then braking pulls a stopped car away and still ends certified; CarRacing's full brake stops
            a car in a step or two and coasting keeps its speed, so no held command does that.
        pull_away: a manoeuvre counts as a recovery only when it ends with room to drive on: an arc of this many
            world units ahead of its end pose clear by ``margin.clearance`` (0..100;
            :func:`~dsafe_agents.recovery.room_to_drive_on`).
            The plan selection likewise keeps a plan that ends moving with room ahead before one that stops the car.
            None: every certified manoeuvre counts, whether or not the car is stuck at its end.
        release_lookahead: while the copilot holds the car, its hand-back needs the human's command, held for up
            to this many steps, to leave a recovery (0..100 steps; never fewer than ``lookahead``): the driver's own
            command must be safe over a longer horizon than the one that fires.
        steer_rate: the most a manoeuvre's steering command moves per step, from the car's last command (0 < r <= 2;
            :func:`~dsafe_agents.recovery.limit_steering`); the plan selection limits the copilot's plans the same
            way, so that what the trigger counted on and what is executed both turn the wheel gradually. None: the
            manoeuvres jump to their steering at once.
    """

    lookahead: int = shipped_field("trigger.recovery.lookahead")
    horizon: int = shipped_field("trigger.recovery.horizon")
    steers: tuple[float, ...] = shipped_field("trigger.recovery.steers")
    longitudinals: tuple[float, ...] = shipped_field("trigger.recovery.longitudinals")
    surrogate: str | None = shipped_field("trigger.recovery.surrogate")
    substeps: int = shipped_field("trigger.recovery.substeps")
    phased: tuple[tuple[float, int, float], ...] = shipped_field("trigger.recovery.phased")
    pull_away: float | None = shipped_field("trigger.recovery.pull_away")
    release_lookahead: int = shipped_field("trigger.recovery.release_lookahead")
    steer_rate: float | None = shipped_field("trigger.recovery.steer_rate")

    def __post_init__(self) -> None:
        object.__setattr__(self, "steers", tuple(float(x) for x in self.steers))
        object.__setattr__(self, "longitudinals", tuple(float(x) for x in self.longitudinals))
        object.__setattr__(self, "phased", tuple(_phase(p) for p in self.phased))
        if len(self.phased) > MAX_MANOEUVRES:
            raise ValueError(f"trigger.recovery.phased must hold at most {MAX_MANOEUVRES} profiles, got "
                             f"{self.phased!r}")
        if self.pull_away is not None:
            _check_range("trigger.recovery.pull_away", self.pull_away, MAX_DISTANCE, "world units")
        _check_int("trigger.recovery.release_lookahead", self.release_lookahead, 0, MAX_LOOKAHEAD)
        rate = self.steer_rate
        if rate is not None and (isinstance(rate, bool) or not isinstance(rate, (int, float))
                                 or not 0 < rate <= MAX_STEER_STEP):
            raise ValueError(f"trigger.recovery.steer_rate must be None or in (0, {MAX_STEER_STEP:g}] per step, "
                             f"got {rate!r}")
        _check_int("trigger.recovery.lookahead", self.lookahead, 0, MAX_LOOKAHEAD)
        _check_int("trigger.recovery.horizon", self.horizon, 1, MAX_LOOKAHEAD)
        _check_int("trigger.recovery.substeps", self.substeps, 1, 20)
        if self.surrogate is not None and (not isinstance(self.surrogate, str) or not self.surrogate):
            raise ValueError(f"trigger.recovery.surrogate must be None or a file name or path, got {self.surrogate!r}")
        for name in ("steers", "longitudinals"):
            values = getattr(self, name)
            if not values or len(values) > MAX_MANOEUVRES or not all(-1.0 <= v <= 1.0 for v in values):
                raise ValueError(f"trigger.recovery.{name} must be 1..{MAX_MANOEUVRES} values in [-1, 1], got "
                                 f"{values!r}")

    def manoeuvres(self) -> torch.Tensor:
        """The recovery manoeuvres ``(B, horizon, 2)``."""
        return recovery_plans(self.horizon, self.steers, self.longitudinals, self.phased)

    def check_dynamics(self, dynamics: Any, certificate: Any, state: Any, prev_state: Any) -> Any:
        """What the manoeuvres are rolled out through at one situation: ``dynamics`` (``F_hat``), or the learned
        ``surrogate`` on ``certificate`` from the yaw rate between ``prev_state`` and ``state``."""
        if self.surrogate is None:
            return dynamics
        from dsafe_agents.learned_surrogate import LearnedSurrogate, yaw_rate

        return LearnedSurrogate.named(self.surrogate).bind(certificate, yaw_rate(prev_state, state))


@dataclass(frozen=True)
class TriggerConfig:
    """The ``trigger`` section of the shared-autonomy config.

    Attributes:
        kind: a name of :data:`TRIGGERS`: ``"risk"`` (the paper's Eq. 3-4) or ``"recoverability"``.
        auto: fire on the trigger's verdict (the paper). False leaves assistance to an explicit request
            (``SharedAutonomyController.request_takeover``); the verdict is still computed and reported.
        risk: the risk trigger's settings.
        recovery: the recoverability trigger's settings (also the manoeuvres plan selection falls back on).
    """

    kind: str = shipped_field("trigger.kind")
    auto: bool = shipped_field("trigger.auto")
    risk: RiskSettings = field(default_factory=RiskSettings)
    recovery: RecoverySettings = field(default_factory=RecoverySettings)

    def __post_init__(self) -> None:
        if self.kind not in TRIGGERS:
            raise ValueError(f"trigger.kind must be one of {sorted(TRIGGERS)}, got {self.kind!r}")
        _check_bool("trigger.auto", self.auto)

    @classmethod
    def paper(cls, **risk: Any) -> TriggerConfig:
        """The paper's trigger (Sec. II-G): η = 0.5 over the whole plan, N = 15, no inaction check; with
        ``MarginConfig(risk=0)`` (no margin) it is the paper's.

        ``risk`` overrides fields of the risk settings (e.g. ``threshold=0.4``).
        """
        settings = RiskSettings(**{**dict(threshold=0.5, horizon=None, inaction=False, samples=15), **risk})
        return cls(kind="risk", auto=True, risk=settings)

    @property
    def needs_intent(self) -> bool:
        """Whether the trigger reads the evaluator's samples at every replan."""
        return TRIGGERS[self.kind].needs_intent

    @property
    def samples(self) -> int:
        """Evaluator samples the trigger draws per replan (0: it draws none)."""
        return self.risk.samples if self.needs_intent else 0

    def build(self, margin: MarginConfig | None = None) -> Trigger:
        """The trigger this section describes, checking with ``margin`` (default: the shipped section)."""
        return TRIGGERS[self.kind](self, margin or MarginConfig())


def _phase(profile: Any) -> tuple[float, int, float]:
    """One ``[first, steps, then]`` profile of ``trigger.recovery.phased``, checked."""
    ok = isinstance(profile, (list, tuple)) and len(profile) == 3
    if ok:
        first, steps, then = profile
        ok = (all(isinstance(v, (int, float)) and not isinstance(v, bool) and -1 <= v <= 1 for v in (first, then))
              and isinstance(steps, (int, float, np.integer)) and not isinstance(steps, bool)
              and float(steps).is_integer() and 0 <= steps <= MAX_LOOKAHEAD)
    if not ok:
        raise ValueError(f"trigger.recovery.phased profiles must be [first, steps, then] with first and then in "
                         f"[-1, 1] and steps in 0..{MAX_LOOKAHEAD}, got {profile!r}")
    return float(first), int(steps), float(then)


def _check_range(name: str, value: Any, hi: float, unit: str) -> None:
    if isinstance(value, bool) or not isinstance(value, (int, float)) or not 0 <= value <= hi:
        raise ValueError(f"{name} must be in [0, {hi:g}] {unit}, got {value!r}")


def _check_bool(name: str, value: Any) -> None:
    if not isinstance(value, bool):
        raise ValueError(f"{name} must be true or false, got {value!r}")


def _check_int(name: str, value: Any, lo: int, hi: int) -> None:
    if isinstance(value, bool) or not isinstance(value, (int, np.integer)) or not lo <= value <= hi:
        raise ValueError(f"{name} must be an integer in {lo}..{hi}, got {value!r}")


class RiskTrigger:
    """The paper's trigger (Eq. 3-4): fire when the risk score exceeds ``η`` (``trigger.auto`` permitting)."""

    name: ClassVar[str] = "risk"
    needs_intent: ClassVar[bool] = True

    def __init__(self, config: TriggerConfig, margin: MarginConfig) -> None:
        self.config, self.margin = config, margin

    def reset(self) -> None:
        """Nothing persists between the replans of this trigger."""

    def check_models(self, evaluator: Any) -> None:
        h, t_pred = self.config.risk.horizon, int(evaluator.config.t_pred)
        if self.needs_intent and h is not None and h > t_pred:
            raise ValueError(f"trigger.risk.horizon={h} exceeds the evaluator's plan horizon t_pred={t_pred}")

    def assess(self, situation: Situation) -> TriggerResult:
        risk = self.config.risk
        if situation.intent is None:
            raise ValueError("the risk trigger needs the evaluator's human-intent samples (Situation.intent)")
        c = situation.context
        a = assess_risk(situation.intent, c.certificate, c.dynamics, c.state, horizon=risk.horizon,
                        margin=self.margin.risk, inaction=risk.inaction, prev_action=c.prev_action,
                        held_action=situation.human_action)
        return TriggerResult(a.score, self.config.auto and a.score > risk.threshold, a)


class RecoverabilityTrigger(RiskTrigger):
    """Fire at the last replans at which the human's command, held, still leaves a certified recovery.

    The verdict is "unsafe" when holding the human's current command for at most ``recovery.lookahead`` steps
    leaves no recovery manoeuvre certified (:func:`~dsafe_agents.recovery.steps_to_unrecoverable`). Its score is
    ``1 - l / (H + 1)`` for the first such number of held steps ``l`` (1: unrecoverable now), 0 when every number
    of held steps within ``H`` is recoverable, with ``H = lookahead`` while the human drives and ``H =
    release_lookahead`` while the copilot holds the car: the same check that fires decides the hand-back
    (``authority.release_threshold``), over a longer horizon.
    """

    name: ClassVar[str] = "recoverability"
    needs_intent: ClassVar[bool] = False

    def __init__(self, config: TriggerConfig, margin: MarginConfig) -> None:
        super().__init__(config, margin)
        self.manoeuvres = config.recovery.manoeuvres()
        if config.recovery.surrogate is not None:  # loaded (and checked) when the trigger is built
            from dsafe_agents.learned_surrogate import LearnedSurrogate

            LearnedSurrogate.named(config.recovery.surrogate)

    def assess(self, situation: Situation) -> TriggerResult:
        rec, c = self.config.recovery, situation.context
        horizon = max(rec.release_lookahead, rec.lookahead) if situation.assisting else rec.lookahead
        held = int(steps_to_unrecoverable(c.certificate, c.checker, c.state, situation.human_action, self.manoeuvres,
                                          max_held=horizon, margin=self.margin, prev_actions=c.prev_action,
                                          substeps=rec.substeps, pull_away=rec.pull_away,
                                          steer_rate=rec.steer_rate)[0])
        score = recovery_score(held, horizon)
        return TriggerResult(score, self.config.auto and 0 <= held <= rec.lookahead)


def recovery_score(held_steps: Any, lookahead: int) -> Any:
    """``1 - l / (lookahead + 1)`` for the first unrecoverable number of held steps ``l`` (``l <= lookahead``);
    0 when there is none (``l = -1`` or beyond the lookahead). Scalars or arrays."""
    h = np.asarray(held_steps)
    out = np.where((h >= 0) & (h <= lookahead), 1.0 - h / (lookahead + 1), 0.0)
    return float(out) if out.ndim == 0 else out


TRIGGERS: dict[str, type] = {cls.name: cls for cls in (RiskTrigger, RecoverabilityTrigger)}
