"""Triggers: when assistance should start (paper Sec. II-A, Eq. 3-4).

A trigger looks at one replanning instant, a :class:`Situation` (the state, the human's command, the
evaluator's human-intent samples, the certificate and the surrogate), and returns a
:class:`TriggerResult`: a risk score in [0, 1] and whether assistance should fire. It may keep state
between replans (persistence); :meth:`Trigger.reset` clears it at the start of an episode.

The same objects decide at run time and in calibration: ``dsafe calibrate-trigger`` drives the validation
drives in closed loop through the controller (:mod:`dsafe_agents.evaluation.trigger_calibration`).

:class:`RiskTrigger` is the paper's: the risk score of Eq. 4 over the evaluator's ``N`` samples, each
scored by its horizon certificate (Eq. 3), fires when it exceeds ``η`` on ``consecutive`` replans in a
row, never during the first ``warmup`` steps. ``TriggerConfig.paper()`` is the paper's setting of it.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any, ClassVar, Protocol

import numpy as np
import torch

from dsafe_agents.defaults import shipped_field
from dsafe_agents.recovery import recovery_plans, steps_to_unrecoverable
from dsafe_agents.risk import MAX_SPEED, RiskAssessment, assess_risk, check_per_speed, check_per_unit

MAX_SAMPLES = 1024  # evaluator samples per replan (memory: samples × t_pred × 2 floats, plus rollouts)
MAX_MARGIN = 100.0  # world units; the tracks are about 13 units wide
MAX_CONSECUTIVE = 1000  # replans
MAX_WARMUP = 100_000  # steps (10 Hz)
MAX_HORIZON = 1000  # steps; the evaluator's own t_pred bounds it further
MAX_LOOKAHEAD = 100  # steps (10 s)
MAX_MANOEUVRES = 32  # steering (and longitudinal) values of the recovery manoeuvres


@dataclass
class Situation:
    """What a trigger sees at one replanning instant.

    Attributes:
        step: step index in the episode (10 Hz).
        state: the car's state ``[x, y, theta, vx, vy]``.
        human_action: the human's command at this step.
        prev_action: the action executed at the previous step (None at the first step).
        intent: ``(N, T, 2)`` human-intent samples of the evaluator (Eq. 1), or None if not drawn.
        certificate: the map's safety certificate ``V``.
        dynamics: the surrogate ``F_hat``.
        prev_state: the car's state a step earlier (None at the first step): its yaw rate for a learned surrogate.
        assisting: whether the copilot holds authority now (any phase but ``human``): the hand-back is being judged.
    """

    step: int
    state: np.ndarray
    human_action: np.ndarray
    prev_action: np.ndarray | None
    intent: torch.Tensor | None
    certificate: Any
    dynamics: Any
    prev_state: np.ndarray | None = None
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


def persistent_fire(above: np.ndarray, steps: np.ndarray, consecutive: int, warmup: int) -> np.ndarray:
    """At each replan: were the last ``consecutive`` scores all above the threshold, and is it past ``warmup``?

    ``above`` and ``steps`` are per replan, in order; returns a boolean array of the same length. The
    controller calls it on its last ``consecutive`` replans, the calibration on whole drives.
    """
    above = np.asarray(above, dtype=bool)
    steps = np.asarray(steps)
    if above.shape != steps.shape:
        raise ValueError(f"above and steps differ in shape: {above.shape} and {steps.shape}")
    run_sum = np.concatenate([[0], np.cumsum(above)])
    idx = np.arange(len(above))
    lo = np.maximum(idx + 1 - consecutive, 0)
    return (run_sum[idx + 1] - run_sum[lo] >= consecutive) & (steps >= warmup)


@dataclass(frozen=True)
class RiskSettings:
    """The ``trigger.risk`` section: the paper's risk trigger (Eq. 3-4).

    Attributes:
        threshold: η in (0, 1): fire when the risk score exceeds it (the paper 0.5).
        horizon: steps of each human-intent plan that Eq. 3 scores, >= 1 and at most the evaluator's t_pred;
            ``None`` is the whole plan (the paper's t_pred = 30).
        margin: a plan counts as unsafe when its horizon certificate is <= ``margin`` (world units,
            0..100; the paper 0).
        inaction: also score the human's current command held over the horizon; unsafe gives score 1
            (beyond the paper).
    """

    threshold: float = shipped_field("trigger.risk.threshold")
    horizon: int | None = shipped_field("trigger.risk.horizon")
    margin: float = shipped_field("trigger.risk.margin")
    inaction: bool = shipped_field("trigger.risk.inaction")

    def __post_init__(self) -> None:
        if not 0 < self.threshold < 1:
            raise ValueError(f"trigger.risk.threshold (eta) must be in (0, 1), got {self.threshold!r}")
        if self.horizon is not None:
            _check_int("trigger.risk.horizon", self.horizon, 1, MAX_HORIZON)
        _check_margin("trigger.risk.margin", self.margin)
        _check_bool("trigger.risk.inaction", self.inaction)


@dataclass(frozen=True)
class RecoverySettings:
    """The ``trigger.recovery`` section: the recoverability trigger and its manoeuvres (:mod:`dsafe_agents.recovery`).

    Attributes:
        lookahead: fire when holding the human's command for at most this many steps leaves no certified
            recovery manoeuvre (0..100 steps of 0.1 s; 0 fires only when the state is already unrecoverable).
        margin: world units a manoeuvre's rollout must stay inside the safe set (0..100): a margin for
            ``F_hat``'s error.
        margin_per_unit: the margin grows by this much per world unit of path the rollout covers, up to
            ``margin`` (:func:`~dsafe_agents.risk.error_margin`; 0..10, None: the constant margin): the
            surrogate's error grows with the distance, so a car at a standstill near the edge is not judged
            unrecoverable by a margin meant for a car at speed.
        margin_per_speed: above ``margin_speed`` the largest margin grows by this much per world unit/s of the
            car's speed (:func:`~dsafe_agents.risk.speed_margin`; 0..10, None: ``margin`` at every speed): braking
            into a bend at speed, ``F_hat`` is optimistic by more than ``margin``.
        margin_speed: the speed (world units/s, 0..1000) above which ``margin_per_speed`` applies.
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
            world units ahead of its end pose clear by ``margin`` (0..100;
            :func:`~dsafe_agents.recovery.room_to_drive_on`).
            The plan selection likewise keeps a plan that ends moving with room ahead before one that stops the car.
            None: every certified manoeuvre counts, whether or not the car is stuck at its end.
        release_lookahead: while the copilot holds the car, its hand-back needs the human's command, held for up
            to this many steps, to leave a recovery (0..100 steps; never fewer than ``lookahead``): the driver's own
            command must be safe over a longer horizon than the one that fires.
    """

    lookahead: int = shipped_field("trigger.recovery.lookahead")
    margin: float = shipped_field("trigger.recovery.margin")
    margin_per_unit: float | None = shipped_field("trigger.recovery.margin_per_unit")
    horizon: int = shipped_field("trigger.recovery.horizon")
    steers: tuple[float, ...] = shipped_field("trigger.recovery.steers")
    longitudinals: tuple[float, ...] = shipped_field("trigger.recovery.longitudinals")
    margin_per_speed: float | None = shipped_field("trigger.recovery.margin_per_speed")
    margin_speed: float = shipped_field("trigger.recovery.margin_speed")
    surrogate: str | None = shipped_field("trigger.recovery.surrogate")
    substeps: int = shipped_field("trigger.recovery.substeps")
    phased: tuple[tuple[float, int, float], ...] = shipped_field("trigger.recovery.phased")
    pull_away: float | None = shipped_field("trigger.recovery.pull_away")
    release_lookahead: int = shipped_field("trigger.recovery.release_lookahead")

    def __post_init__(self) -> None:
        object.__setattr__(self, "steers", tuple(float(x) for x in self.steers))
        object.__setattr__(self, "longitudinals", tuple(float(x) for x in self.longitudinals))
        object.__setattr__(self, "phased", tuple(_phase(p) for p in self.phased))
        if len(self.phased) > MAX_MANOEUVRES:
            raise ValueError(f"trigger.recovery.phased must hold at most {MAX_MANOEUVRES} profiles, got "
                             f"{self.phased!r}")
        if self.pull_away is not None:
            _check_margin("trigger.recovery.pull_away", self.pull_away)
        _check_int("trigger.recovery.release_lookahead", self.release_lookahead, 0, MAX_LOOKAHEAD)
        _check_int("trigger.recovery.lookahead", self.lookahead, 0, MAX_LOOKAHEAD)
        _check_int("trigger.recovery.horizon", self.horizon, 1, MAX_LOOKAHEAD)
        _check_margin("trigger.recovery.margin", self.margin)
        check_per_unit("trigger.recovery.margin_per_unit", self.margin_per_unit)
        check_per_speed("trigger.recovery.margin_per_speed", self.margin_per_speed)
        _check_range("trigger.recovery.margin_speed", self.margin_speed, MAX_SPEED, "world units/s")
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
        num_samples: N evaluator samples per replan (1..1024; the paper 15): the risk score's, and the ones the
            human plan handed over is chosen from.
        consecutive: replans in a row whose verdict is "unsafe" before firing (1..1000; the paper 1).
        warmup: no firing during the first steps of an episode (0..100000 steps; the paper 0).
        auto: fire on the trigger's verdict (the paper). False leaves assistance to an explicit request
            (``SharedAutonomyController.request_takeover``); the verdict is still computed and reported.
        risk: the risk trigger's settings.
        recovery: the recoverability trigger's settings (also the manoeuvres plan selection falls back on).
    """

    kind: str = shipped_field("trigger.kind")
    num_samples: int = shipped_field("trigger.num_samples")
    consecutive: int = shipped_field("trigger.consecutive")
    warmup: int = shipped_field("trigger.warmup")
    auto: bool = shipped_field("trigger.auto")
    risk: RiskSettings = field(default_factory=RiskSettings)
    recovery: RecoverySettings = field(default_factory=RecoverySettings)

    def __post_init__(self) -> None:
        if self.kind not in TRIGGERS:
            raise ValueError(f"trigger.kind must be one of {sorted(TRIGGERS)}, got {self.kind!r}")
        _check_int("trigger.num_samples", self.num_samples, 1, MAX_SAMPLES)
        _check_int("trigger.consecutive", self.consecutive, 1, MAX_CONSECUTIVE)
        _check_int("trigger.warmup", self.warmup, 0, MAX_WARMUP)
        _check_bool("trigger.auto", self.auto)

    @classmethod
    def paper(cls, **risk: Any) -> TriggerConfig:
        """The paper's trigger (Sec. II-G): η = 0.5 over the whole plan, N = 15, no margin, no inaction check.

        ``risk`` overrides fields of the risk settings (e.g. ``threshold=0.4``).
        """
        settings = RiskSettings(**{**dict(threshold=0.5, horizon=None, margin=0.0, inaction=False), **risk})
        return cls(kind="risk", num_samples=15, consecutive=1, warmup=0, auto=True, risk=settings)

    @property
    def needs_intent(self) -> bool:
        """Whether the trigger reads the evaluator's samples at every replan."""
        return TRIGGERS[self.kind].needs_intent

    def build(self) -> Trigger:
        """The trigger this section describes."""
        return TRIGGERS[self.kind](self)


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


def _check_margin(name: str, value: Any) -> None:
    _check_range(name, value, MAX_MARGIN, "world units")


def _check_bool(name: str, value: Any) -> None:
    if not isinstance(value, bool):
        raise ValueError(f"{name} must be true or false, got {value!r}")


def _check_int(name: str, value: Any, lo: int, hi: int) -> None:
    if isinstance(value, bool) or not isinstance(value, (int, np.integer)) or not lo <= value <= hi:
        raise ValueError(f"{name} must be an integer in {lo}..{hi}, got {value!r}")


class RiskTrigger:
    """The paper's trigger (Eq. 3-4) with the persistence and warm-up of :class:`TriggerConfig`."""

    name: ClassVar[str] = "risk"
    needs_intent: ClassVar[bool] = True

    def __init__(self, config: TriggerConfig) -> None:
        self.config = config
        self.reset()

    def reset(self) -> None:
        self._above: list[bool] = []
        self._steps: list[int] = []

    def check_models(self, evaluator: Any) -> None:
        h, t_pred = self.config.risk.horizon, int(evaluator.config.t_pred)
        if self.needs_intent and h is not None and h > t_pred:
            raise ValueError(f"trigger.risk.horizon={h} exceeds the evaluator's plan horizon t_pred={t_pred}")

    def assess(self, situation: Situation) -> TriggerResult:
        risk = self.config.risk
        if situation.intent is None:
            raise ValueError("the risk trigger needs the evaluator's human-intent samples (Situation.intent)")
        a = assess_risk(situation.intent, situation.certificate, situation.dynamics, situation.state,
                        horizon=risk.horizon, margin=risk.margin, inaction=risk.inaction,
                        prev_action=situation.prev_action, held_action=situation.human_action)
        return TriggerResult(a.score, self._persist(a.score > risk.threshold, situation.step), a)

    def _persist(self, unsafe: bool, step: int) -> bool:
        """The verdict after persistence and warm-up (:func:`persistent_fire` on the last replans)."""
        cfg = self.config
        self._above = (self._above + [unsafe])[-cfg.consecutive:]
        self._steps = (self._steps + [int(step)])[-cfg.consecutive:]
        return cfg.auto and bool(persistent_fire(self._above, self._steps, cfg.consecutive, cfg.warmup)[-1])


class RecoverabilityTrigger(RiskTrigger):
    """Fire at the last replans at which the human's command, held, still leaves a certified recovery.

    The verdict is "unsafe" when holding the human's current command for at most ``recovery.lookahead`` steps
    leaves no recovery manoeuvre certified (:func:`~dsafe_agents.recovery.steps_to_unrecoverable`). Its score is
    ``1 - l / (H + 1)`` for the first such number of held steps ``l`` (1: unrecoverable now), 0 when every number
    of held steps within ``H`` is recoverable, with ``H = lookahead`` while the human drives and ``H =
    release_lookahead`` while the copilot holds the car: the same check that fires decides the hand-back
    (``authority.release_threshold``), over a longer horizon. Persistence and warm-up are the risk trigger's.
    """

    name: ClassVar[str] = "recoverability"
    needs_intent: ClassVar[bool] = False

    def __init__(self, config: TriggerConfig) -> None:
        super().__init__(config)
        self.manoeuvres = config.recovery.manoeuvres()
        if config.recovery.surrogate is not None:  # loaded (and checked) when the trigger is built
            from dsafe_agents.learned_surrogate import LearnedSurrogate

            LearnedSurrogate.named(config.recovery.surrogate)

    def assess(self, situation: Situation) -> TriggerResult:
        rec = self.config.recovery
        dynamics = rec.check_dynamics(situation.dynamics, situation.certificate, situation.state, situation.prev_state)
        horizon = max(rec.release_lookahead, rec.lookahead) if situation.assisting else rec.lookahead
        held = int(steps_to_unrecoverable(situation.certificate, dynamics, situation.state,
                                          situation.human_action, self.manoeuvres, max_held=horizon,
                                          margin=rec.margin, margin_per_unit=rec.margin_per_unit,
                                          prev_actions=situation.prev_action, margin_per_speed=rec.margin_per_speed,
                                          margin_speed=rec.margin_speed, substeps=rec.substeps,
                                          pull_away=rec.pull_away)[0])
        score = recovery_score(held, horizon)
        return TriggerResult(score, self._persist(0 <= held <= rec.lookahead, situation.step))


def recovery_score(held_steps: Any, lookahead: int) -> Any:
    """``1 - l / (lookahead + 1)`` for the first unrecoverable number of held steps ``l`` (``l <= lookahead``);
    0 when there is none (``l = -1`` or beyond the lookahead). Scalars or arrays."""
    h = np.asarray(held_steps)
    out = np.where((h >= 0) & (h <= lookahead), 1.0 - h / (lookahead + 1), 0.0)
    return float(out) if out.ndim == 0 else out


TRIGGERS: dict[str, type] = {cls.name: cls for cls in (RiskTrigger, RecoverabilityTrigger)}
