"""The authority schedule: who drives, and the forward-diffusion ratio ρ (paper Sec. II-E).

A state machine advanced once per replanning instant by :meth:`AuthoritySchedule.update` with the
trigger's verdict (fire) and its risk score. Phases:

* ``human``: the human's action is executed; the trigger fires → ``handover`` (assistance triggered);
* ``handover``: the copilot plan partially diffused from the human plan; ρ rises linearly from ``ρ_min``
  to 1 over ``ramp_replans`` replans; ρ = 1 → ``copilot``;
* ``copilot``: the guided copilot plan (ρ = 1); the risk stayed below ``release_threshold`` for
  ``release_time`` s → ``handback``; a takeover that comes within ``release_time`` s of the last hand-back (a
  re-take) multiplies the calm time the next hand-back needs by ``retake_backoff``, so that a driver who takes
  the car back into the hazard is not handed it again at once (hysteresis in time);
* ``handback``: partial diffusion with ρ falling from 1 to ``ρ_min``; ρ below ``ρ_min`` → ``human``;
  the trigger fires again → ``handover`` from the current ρ.

The hand-back ramp (``handback="ramp"``) reverses the forward one for the paper's own reason: a jump
from copilot to human commands is the abrupt transition hard switching is penalised for.
``handback="instant"`` gives the car back at once; ``release_time=None`` never does (the paper stops at
full takeover).

Variants for the methods that do not ramp: :class:`InstantSchedule` (ρ jumps 0 ↔ 1: the hard switch),
:class:`CopilotSchedule` (the copilot always drives) and :class:`ShadowSchedule` (the human always
drives; it reports when assistance would have come).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import ClassVar

from dsafe_agents.shipped import shipped_field
from dsafe_env.kinematics import CONTROL_PERIOD

PHASES = ("human", "handover", "copilot", "handback")
HANDBACKS = ("ramp", "instant")
MAX_RAMP = 1000  # replans
MAX_RELEASE_TIME = 3600.0  # s
EPS = 1e-9  # ρ and seconds are compared with this tolerance
MAX_BACKOFF = 100.0


@dataclass(frozen=True)
class AuthorityConfig:
    """The ``authority`` section of the shared-autonomy config.

    Attributes:
        rho_min: ρ at the first assisted replan, in [0, 1] (the paper 0.3, Fig. 5b).
        ramp_replans: replans over which ρ rises from ρ_min to 1 (1..1000; 1 goes straight to 1). With a
            replan at every 10 Hz step, 7 gives a 0.7 s handover, as in the paper's Fig. 6.
        release_threshold: the risk score under which the copilot may hand control back, in [0, 1).
        release_time: seconds the risk must stay under ``release_threshold`` before handing back
            (0 < t <= 3600); ``None`` never hands back.
        handback: ``"ramp"`` (ρ falls back over ``ramp_replans`` replans) or ``"instant"``.
        retake_backoff: factor (1..100) on the calm time before the next hand-back after each re-take; 1: none.
    """

    rho_min: float = shipped_field("authority.rho_min")
    ramp_replans: int = shipped_field("authority.ramp_replans")
    release_threshold: float = shipped_field("authority.release_threshold")
    release_time: float | None = shipped_field("authority.release_time")
    handback: str = shipped_field("authority.handback")
    retake_backoff: float = shipped_field("authority.retake_backoff")

    def __post_init__(self) -> None:
        if not 0.0 <= self.rho_min <= 1.0:
            raise ValueError(f"authority.rho_min must be in [0, 1], got {self.rho_min!r}")
        r = self.ramp_replans
        if isinstance(r, bool) or not isinstance(r, int) or not 1 <= r <= MAX_RAMP:
            raise ValueError(f"authority.ramp_replans must be an integer in 1..{MAX_RAMP}, got {r!r}")
        if not 0.0 <= self.release_threshold < 1.0:
            raise ValueError(f"authority.release_threshold must be in [0, 1), got {self.release_threshold!r}")
        if self.release_time is not None and not 0 < self.release_time <= MAX_RELEASE_TIME:
            raise ValueError(f"authority.release_time must be None or in (0, {MAX_RELEASE_TIME:g}] s, got "
                             f"{self.release_time!r}")
        if isinstance(self.retake_backoff, bool) or not 1.0 <= self.retake_backoff <= MAX_BACKOFF:
            raise ValueError(f"authority.retake_backoff must be in [1, {MAX_BACKOFF:g}], got {self.retake_backoff!r}")
        if self.handback not in HANDBACKS:
            raise ValueError(f"authority.handback must be one of {HANDBACKS}, got {self.handback!r}")

    @property
    def rho_step(self) -> float:
        """The change of ρ per replan on a ramp."""
        n = self.ramp_replans
        return 1.0 if n == 1 else (1.0 - self.rho_min) / (n - 1)


class AuthoritySchedule:
    """The ρ ramp and hand-back of Sec. II-E (module docstring).

    Args:
        config: the authority section.
        t_exec: steps between two replans (the calm time before a hand-back counts in steps).
    """

    instant: ClassVar[bool] = False

    def __init__(self, config: AuthorityConfig, t_exec: int) -> None:
        self.config, self.t_exec = config, int(t_exec)
        self.reset()

    def reset(self) -> None:
        self.phase, self.rho, self._calm_steps = "human", 0.0, 0
        self._since_handback: int | None = None  # steps the human has driven since the last hand-back
        self.hold = 1.0  # the factor on release_time the next hand-back needs

    @property
    def _jumps(self) -> bool:
        return self.instant or self.config.ramp_replans == 1

    def update(self, fire: bool, score: float) -> bool:
        """Advance one replan; returns whether assistance was triggered (the first fire from ``human``)."""
        cfg, up = self.config, self.config.rho_step
        if self.phase == "human" and self._since_handback is not None:
            self._since_handback += self.t_exec
        if fire and self.phase in ("human", "handback"):
            first = self.phase == "human"
            if first:
                retake = self._since_handback is not None and self._since_handback * CONTROL_PERIOD <= (
                    cfg.release_time or 0.0) + EPS
                self.hold = self.hold * cfg.retake_backoff if retake else 1.0
            if self._jumps:
                self.phase, self.rho = "copilot", 1.0
            else:  # a new handover starts at ρ_min; a hand-back that meets risk again ramps up from its ρ
                self.phase, self.rho = "handover", (cfg.rho_min if first else self.rho)
            self._calm_steps = 0
            return first
        if self.phase == "handover":
            self.rho = min(1.0, self.rho + up)
            if self.rho >= 1.0 - EPS:
                self.phase, self.rho = "copilot", 1.0
        elif self.phase == "copilot":
            self._release(score)
        elif self.phase == "handback":
            self.rho -= up
            if self.rho < cfg.rho_min - EPS:
                self._to_human()
        return False

    def _release(self, score: float) -> None:
        """Count the calm replans and start the hand-back after ``release_time`` (times ``hold``) of them."""
        cfg = self.config
        self._calm_steps = self._calm_steps + self.t_exec if score < cfg.release_threshold else 0
        if cfg.release_time is None or self._calm_steps * CONTROL_PERIOD < cfg.release_time * self.hold - EPS:
            return
        self._calm_steps = 0
        if self._jumps or cfg.handback == "instant":
            self._to_human()
        else:
            self.phase, self.rho = "handback", 1.0 - cfg.rho_step

    def _to_human(self) -> None:
        self.phase, self.rho, self._since_handback = "human", 0.0, 0

    def raise_to(self, rho: float) -> None:
        """Escalation: ρ rises to the level the certificate needed; it never falls back within a handover. A
        hand-back is left alone: whether the car goes back is the trigger's call on the driver's commands, not
        the copilot's on its own plans."""
        if self.phase != "handback" and rho > self.rho + EPS:
            self.rho = rho
            self.phase = "copilot" if rho >= 1.0 - EPS else "handover"


class InstantSchedule(AuthoritySchedule):
    """The hard switch: ρ jumps 0 → 1 at the trigger and back to 0 at the release."""

    instant = True


class CopilotSchedule(AuthoritySchedule):
    """The copilot drives from the first step (ρ = 1 throughout)."""

    def reset(self) -> None:
        self.phase, self.rho, self._calm_steps = "copilot", 1.0, 0

    def update(self, fire: bool, score: float) -> bool:
        self.phase, self.rho = "copilot", 1.0
        return False


class ShadowSchedule(AuthoritySchedule):
    """The human always drives; ``update`` reports the first replan at which assistance would have come."""

    def reset(self) -> None:
        super().reset()
        self._ever = False

    def update(self, fire: bool, score: float) -> bool:
        first = fire and not self._ever
        self._ever |= fire
        return first
