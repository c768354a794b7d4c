"""Triggers: when assistance should start (paper Sec. II-A, Eq. 3-4).

A trigger looks at one replanning instant, a :class:`Situation` (the state, the human's command, the
evaluator's human-intent samples, the certificate and the surrogate), and returns a
:class:`TriggerResult`: a risk score in [0, 1] and whether assistance should fire. It may keep state
between replans (persistence); :meth:`Trigger.reset` clears it at the start of an episode.

The same objects decide at run time (the controller calls :meth:`Trigger.assess`) and in calibration
(``dsafe calibrate-trigger`` records the drives once and replays the trigger's rule over them with
:meth:`RiskTrigger.replay`), so one rule decides in both.

:class:`RiskTrigger` is the paper's: the risk score of Eq. 4 over the evaluator's ``N`` samples, each
scored by its horizon certificate (Eq. 3), fires when it exceeds ``η`` on ``consecutive`` replans in a
row, never during the first ``warmup`` steps. ``TriggerConfig.paper()`` is the paper's setting of it.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any, ClassVar, Protocol

import numpy as np
import torch

from dsafe_agents.defaults import shipped_field
from dsafe_agents.risk import RiskAssessment, assess_risk, inaction_override, risk_score

MAX_SAMPLES = 1024  # evaluator samples per replan (memory: samples × t_pred × 2 floats, plus rollouts)
MAX_MARGIN = 100.0  # world units; the tracks are about 13 units wide
MAX_CONSECUTIVE = 1000  # replans
MAX_WARMUP = 100_000  # steps (10 Hz)
MAX_HORIZON = 1000  # steps; the evaluator's own t_pred bounds it further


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
    """

    step: int
    state: np.ndarray
    human_action: np.ndarray
    prev_action: np.ndarray | None
    intent: torch.Tensor | None
    certificate: Any
    dynamics: Any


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
class TriggerConfig:
    """The ``trigger`` section of the shared-autonomy config.

    Attributes:
        kind: a name of :data:`TRIGGERS` (``"risk"``: Eq. 3-4).
        num_samples: N evaluator samples per replan, 1..1024 (the paper 15).
        threshold: η in (0, 1): fire when the risk score exceeds it (the paper 0.5).
        horizon: steps of each human-intent plan that Eq. 3 scores, >= 1 and at most the evaluator's t_pred;
            ``None`` is the whole plan (the paper's t_pred = 30).
        margin: a plan counts as unsafe when its horizon certificate is <= ``margin`` (world units,
            0..100; the paper 0).
        inaction: also score the human's current command held over the horizon; unsafe gives score 1
            (beyond the paper).
        consecutive: replans in a row whose score exceeds η before firing (1..1000; the paper 1).
        warmup: no firing during the first steps of an episode (0..100000 steps; the paper 0).
        auto: fire on the risk score (the paper). False leaves assistance to an explicit request
            (``SharedAutonomyController.request_takeover``); the score is still computed and reported.
    """

    kind: str = shipped_field("trigger.kind")
    num_samples: int = shipped_field("trigger.num_samples")
    threshold: float = shipped_field("trigger.threshold")
    horizon: int | None = shipped_field("trigger.horizon")
    margin: float = shipped_field("trigger.margin")
    inaction: bool = shipped_field("trigger.inaction")
    consecutive: int = shipped_field("trigger.consecutive")
    warmup: int = shipped_field("trigger.warmup")
    auto: bool = shipped_field("trigger.auto")

    def __post_init__(self) -> None:
        if self.kind not in TRIGGERS:
            raise ValueError(f"trigger.kind must be one of {sorted(TRIGGERS)}, got {self.kind!r}")
        _check_int("trigger.num_samples", self.num_samples, 1, MAX_SAMPLES)
        if not 0 < self.threshold < 1:
            raise ValueError(f"trigger.threshold (eta) must be in (0, 1), got {self.threshold!r}")
        if self.horizon is not None:
            _check_int("trigger.horizon", self.horizon, 1, MAX_HORIZON)
        if not 0 <= self.margin <= MAX_MARGIN:
            raise ValueError(f"trigger.margin must be in [0, {MAX_MARGIN:g}] world units, got {self.margin!r}")
        _check_int("trigger.consecutive", self.consecutive, 1, MAX_CONSECUTIVE)
        _check_int("trigger.warmup", self.warmup, 0, MAX_WARMUP)
        for name in ("inaction", "auto"):
            if not isinstance(getattr(self, name), bool):
                raise ValueError(f"trigger.{name} must be true or false, got {getattr(self, name)!r}")

    @classmethod
    def paper(cls, **overrides: Any) -> TriggerConfig:
        """The paper's trigger (Sec. II-G): η = 0.5 over the whole plan, N = 15, no margin, no inaction check."""
        values = dict(kind="risk", num_samples=15, threshold=0.5, horizon=None, margin=0.0, inaction=False,
                      consecutive=1, warmup=0, auto=True)
        return cls(**{**values, **overrides})

    def build(self) -> Trigger:
        """The trigger this section describes."""
        return TRIGGERS[self.kind](self)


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

    def assess(self, situation: Situation) -> TriggerResult:
        cfg = self.config
        if situation.intent is None:
            raise ValueError("the risk trigger needs the evaluator's human-intent samples (Situation.intent)")
        a = assess_risk(situation.intent, situation.certificate, situation.dynamics, situation.state,
                        horizon=cfg.horizon, margin=cfg.margin, inaction=cfg.inaction,
                        prev_action=situation.prev_action, held_action=situation.human_action)
        self._above = (self._above + [a.score > cfg.threshold])[-cfg.consecutive:]
        self._steps = (self._steps + [int(situation.step)])[-cfg.consecutive:]
        fire = cfg.auto and bool(persistent_fire(self._above, self._steps, cfg.consecutive, cfg.warmup)[-1])
        return TriggerResult(a.score, fire, a)

    def scores(self, min_certificate: np.ndarray, held_certificate: np.ndarray | None) -> np.ndarray:
        """Eq. 4 at every replan of a recorded drive from its samples' certificates ``(R, N)`` (calibration)."""
        held = held_certificate if self.config.inaction else None
        return inaction_override(risk_score(min_certificate, self.config.margin), held, self.config.margin)

    def replay(self, steps: np.ndarray, scores: np.ndarray) -> int | None:
        """The step of the first firing on a recorded drive (its replans' steps and risk scores), or None."""
        cfg = self.config
        fire = persistent_fire(np.asarray(scores) > cfg.threshold, steps, cfg.consecutive, cfg.warmup)
        hit = np.flatnonzero(fire)
        return int(np.asarray(steps)[hit[0]]) if len(hit) else None


TRIGGERS: dict[str, type] = {RiskTrigger.name: RiskTrigger}
