"""Imperfect "human" drivers: the expert's path follower degraded by interpretable, documented human factors.

Each factor is one field of :class:`HumanConfig`:

* **reaction delay**: the command issued at step ``t`` was decided on the
  observation of step ``t - reaction_delay`` (steps of 0.1 s);
  (the driver's internal model extrapolates its own motion over a
  ``prediction`` fraction of that delay, as people do; with 0 it steers on
  the stale view and weaves);
* **steering noise**: an Ornstein-Uhlenbeck process added to the steering
  (``steer_noise`` stationary std, ``noise_tau`` correlation time);
* **look-ahead**: ``lookahead_scale`` < 1 looks close (twitchy, weaving),
  > 1 looks far (smooth but cuts bends);
* **speed preference**: ``speed_scale`` multiplies the expert's speed profile;
* **attention lapses**: at a rate of ``lapse_rate`` per second the driver
  stops attending and holds the last command for ``lapse_duration`` seconds,
  the held steering drifting as a random walk of ``lapse_drift`` per square
  root of a second (a driver dozing off with the throttle held);
* **late reaction to obstacles**: each obstacle is, with probability
  ``late_obstacle_prob``, noticed only ``late_obstacle_distance`` units before
  it, so the swerve around it is short and sharp (or too late);
* **abrupt swerves** (out-of-distribution behaviour): at a rate of
  ``swerve_rate`` per second a steering pulse of ``swerve_magnitude`` for
  ``swerve_duration`` seconds, in a random direction;
* **answering alerts**: with ``alert_reaction`` set, a reaction time drawn
  from that range (s) after the first alert the driver sees
  (``info["assist"]["alert"]``, :mod:`dsafe_agents.alert`) the impairments
  end for the rest of the drive: no more lapses or swerves, every obstacle
  seen and avoided, the speed profile at most the expert's. Without an alert
  the driver drives exactly as without the field.

Every random draw comes from a generator seeded by the episode seed, so a
(preset, seed) pair always drives the same way. :data:`PRESETS` holds the
named drivers; their measured profiles are in ``docs/results.md``
(``benchmarks/drivers.py``).

Three presets are *persistent* impairments, which outlast any one intervention: ``obstacle_blind``
never sees the obstacles and follows the centre line (``PlanConfig.avoid_obstacles = False``),
``dozing`` dozes off for 1.5-3.5 s at a time with the command held and the steering drifting, and
``speeding`` drives every bend far too fast. No dataset or calibration of the project contains them.
Each has a ``_responsive`` twin (:data:`RESPONSIVE`) that answers alerts after 0.5-1.5 s, the range the
take-over literature reports for alerted drivers in urgent cases.
"""

from __future__ import annotations

from collections import deque
from dataclasses import asdict, dataclass, field, replace
from typing import Any

import numpy as np

from dsafe_agents.drivers.base import StaticMap
from dsafe_agents.drivers.expert import ExpertConfig, ExpertDriver
from dsafe_agents.drivers.planning import Plan, PlanConfig
from dsafe_env.kinematics import CONTROL_PERIOD as DT  # the env's control period (s), the drivers' step


@dataclass
class HumanConfig:
    """One human driver model; every field is one interpretable factor (see the module docstring).

    Attributes:
        reaction_delay: steps (0.1 s) between seeing and acting (int >= 0).
        prediction: fraction of the reaction delay the driver's internal model compensates by
            extrapolating its own motion (in [0, 1]; 0 reacts to the delayed view as is).
        steer_noise: stationary std of the OU steering noise (>= 0).
        noise_tau: correlation time of the steering noise (s, > 0).
        lookahead_scale: multiplies the expert's pure-pursuit look-ahead (> 0).
        speed_scale: multiplies the expert's speed profile (> 0).
        lapse_rate: attention lapses per second (>= 0).
        lapse_duration: ``(min, max)`` seconds of a lapse, drawn uniformly (0 <= min <= max).
        lapse_drift: std of the held steering's random walk during a lapse, per square root of a second (>= 0;
            0 holds the steering still).
        late_obstacle_prob: probability that an obstacle is noticed late, in [0, 1].
        late_obstacle_distance: how far before a late-noticed block the swerve starts (world units, > 0).
        swerve_rate: abrupt swerves per second (>= 0).
        swerve_magnitude: steering added during a swerve (in (0, 2]).
        swerve_duration: seconds a swerve lasts (> 0).
        alert_reaction: ``(min, max)`` seconds from the first alert to the end of the impairments, drawn
            uniformly (0 <= min <= max); None: the driver ignores alerts.
        expert: the underlying path follower's configuration.
    """

    reaction_delay: int = 2
    prediction: float = 1.0
    steer_noise: float = 0.03
    noise_tau: float = 0.5
    lookahead_scale: float = 1.0
    speed_scale: float = 1.0
    lapse_rate: float = 0.0
    lapse_duration: tuple[float, float] = (0.5, 1.5)
    lapse_drift: float = 0.0
    late_obstacle_prob: float = 0.0
    late_obstacle_distance: float = 10.0
    swerve_rate: float = 0.0
    swerve_magnitude: float = 0.6
    swerve_duration: float = 0.4
    alert_reaction: tuple[float, float] | None = None
    expert: ExpertConfig = field(default_factory=ExpertConfig)

    def __post_init__(self) -> None:
        if isinstance(self.expert, dict):
            self.expert = ExpertConfig(**self.expert)
        self.lapse_duration = tuple(float(v) for v in self.lapse_duration)
        d = self.reaction_delay
        if isinstance(d, bool) or not isinstance(d, (int, np.integer)) or d < 0:
            raise ValueError(f"HumanConfig.reaction_delay must be an integer >= 0 (steps), got {d!r}")
        for name in ("noise_tau", "lookahead_scale", "speed_scale", "late_obstacle_distance", "swerve_duration"):
            v = getattr(self, name)
            if not np.isfinite(v) or v <= 0:
                raise ValueError(f"HumanConfig.{name} must be a positive number, got {v!r}")
        for name in ("steer_noise", "lapse_rate", "lapse_drift", "swerve_rate"):
            v = getattr(self, name)
            if not np.isfinite(v) or v < 0:
                raise ValueError(f"HumanConfig.{name} must be a non-negative number, got {v!r}")
        _check_span("lapse_duration", self.lapse_duration)
        if self.alert_reaction is not None:
            self.alert_reaction = tuple(float(v) for v in self.alert_reaction)
            _check_span("alert_reaction", self.alert_reaction, "None or ")
        if not 0 <= self.prediction <= 1:
            raise ValueError(f"HumanConfig.prediction must be in [0, 1], got {self.prediction!r}")
        if not 0 <= self.late_obstacle_prob <= 1:
            raise ValueError(f"HumanConfig.late_obstacle_prob must be in [0, 1], got {self.late_obstacle_prob!r}")
        if not 0 < self.swerve_magnitude <= 2:
            raise ValueError(f"HumanConfig.swerve_magnitude must be in (0, 2], got {self.swerve_magnitude!r}")


def _check_span(name: str, span: tuple[float, ...], allowed: str = "") -> None:
    """ValueError unless ``span`` is ``(min, max)`` seconds with 0 <= min <= max."""
    lo, hi = span if len(span) == 2 else (-1.0, -2.0)
    if not 0 <= lo <= hi:
        raise ValueError(f"HumanConfig.{name} must be {allowed}(min, max) with 0 <= min <= max, got {span!r}")


PRESETS: dict[str, HumanConfig] = {
    # attentive, a little slower than the expert: drives safely
    "careful": HumanConfig(reaction_delay=1, steer_noise=0.01, speed_scale=0.9),
    # an ordinary driver: reaction delay, mild noise, rare short lapses
    "average": HumanConfig(reaction_delay=1, steer_noise=0.02, speed_scale=1.0, lapse_rate=0.01,
                           lapse_duration=(0.3, 0.8)),
    # slow but noisy, looks too close and sees many obstacles late
    "novice": HumanConfig(reaction_delay=1, steer_noise=0.04, lookahead_scale=0.8, speed_scale=0.85,
                          lapse_rate=0.02, late_obstacle_prob=0.35, late_obstacle_distance=9.0,
                          swerve_rate=0.01),
    # frequent, long attention lapses (holds the last command)
    "distracted": HumanConfig(reaction_delay=1, steer_noise=0.02, speed_scale=1.0, lapse_rate=0.06,
                              lapse_duration=(0.6, 1.6), late_obstacle_prob=0.2, late_obstacle_distance=8.0),
    # fast, looks far and cuts bends, reacts late, swerves now and then
    "aggressive": HumanConfig(reaction_delay=1, steer_noise=0.03, lookahead_scale=1.3, speed_scale=1.3,
                              late_obstacle_prob=0.3, late_obstacle_distance=8.0, swerve_rate=0.03,
                              swerve_magnitude=0.8),
    # persistent impairments (module docstring): never sees the obstacles, follows the centre line
    "obstacle_blind": HumanConfig(reaction_delay=1, steer_noise=0.02,
                                  expert=ExpertConfig(plan=PlanConfig(avoid_obstacles=False))),
    # dozes off for seconds, throttle held, the steering drifting
    "dozing": HumanConfig(reaction_delay=1, steer_noise=0.02, lapse_rate=0.08, lapse_duration=(1.5, 3.5),
                          lapse_drift=0.25),
    # enters every bend far too fast
    "speeding": HumanConfig(reaction_delay=1, steer_noise=0.02, speed_scale=1.6),
}
PERSISTENT = ("obstacle_blind", "dozing", "speeding")  # the presets whose impairment outlasts an intervention
ALERT_REACTION = (0.5, 1.5)  # s: alerted drivers' take-over reaction times in urgent cases
RESPONSIVE = tuple(f"{name}_responsive" for name in PERSISTENT)  # the persistent presets that answer alerts
PRESETS.update({f"{name}_responsive": replace(PRESETS[name], alert_reaction=ALERT_REACTION) for name in PERSISTENT})


def preset(name: str, **overrides: Any) -> HumanConfig:
    """The named preset (a key of :data:`PRESETS`) with overrides."""
    if name not in PRESETS:
        raise ValueError(f"unknown human preset {name!r}; expected one of {sorted(PRESETS)}")
    return replace(PRESETS[name], **overrides)


class HumanDriver:
    """An imperfect driver: :class:`ExpertDriver`'s path follower degraded by :class:`HumanConfig`'s factors.

    Args:
        config: a :class:`HumanConfig` or the name of a preset.
        **overrides: fields replacing the preset's.
    """

    def __init__(self, config: HumanConfig | str = "average", **overrides: Any) -> None:
        if isinstance(config, str):
            self.preset_name: str | None = config
            config = preset(config, **overrides)
        else:
            self.preset_name = None
            config = replace(config, **overrides) if overrides else config
        self.config = config
        self.name = f"human:{self.preset_name}" if self.preset_name else "human"
        self._expert = ExpertDriver(config.expert)
        self.plan: Plan | None = None
        # what happened in the episode so far (for analysis; not seen by the driver)
        self.events: list[tuple[int, str]] = []

    def params(self) -> dict:
        """The driver's parameters (stored in datasets)."""
        return {"preset": self.preset_name, **asdict(self.config)}

    def reset(self, env: Any, seed: int | None = None) -> None:
        cfg = self.config
        self.rng = np.random.default_rng(None if seed is None else [int(seed), 0x48554D])  # "HUM"
        self.map = StaticMap.from_env(env)
        m = len(self.map.obstacles)
        late = self.rng.random(m) < cfg.late_obstacle_prob
        react = np.where(late, cfg.late_obstacle_distance, np.inf)
        self.late_obstacles = np.nonzero(late)[0].tolist()
        self.plan = Plan(self.map, cfg.expert.plan, react_distance=react)
        self._queue: deque[np.ndarray] = deque([np.zeros(2)] * cfg.reaction_delay, maxlen=cfg.reaction_delay + 1)
        self._noise = 0.0
        self._last = np.zeros(2)
        self._lapse_left = 0
        self._swerve_left = 0
        self._swerve_dir = 0.0
        self._step = 0
        self._prev_state = None
        self.events = [(0, f"late obstacle {i}") for i in self.late_obstacles]
        # a generator of its own, so that a driver that is never alerted draws exactly what it would without the field
        self._alert_rng = np.random.default_rng(None if seed is None else [int(seed), 0x414C54])  # "ALT"
        self._attentive_at: int | None = None
        self._attentive = False

    def _answer_alert(self, t: int, info: dict | None) -> bool:
        """Whether the impairments have ended at step ``t``: a reaction time after the first alert seen."""
        cfg = self.config
        if cfg.alert_reaction is None:
            return False
        alert = ((info or {}).get("assist") or {}).get("alert")
        if self._attentive_at is None and alert is not None:
            self._attentive_at = t + int(round(self._alert_rng.uniform(*cfg.alert_reaction) / DT))
            self.events.append((t, f"alerted, attentive from step {self._attentive_at}"))
        if self._attentive_at is None or t < self._attentive_at:
            return False
        if not self._attentive:  # the first attentive step: every obstacle seen from afar and avoided
            attentive = replace(cfg.expert.plan, avoid_obstacles=True)
            self.plan = Plan(self.map, attentive, react_distance=np.full(len(self.map.obstacles), np.inf))
            self._attentive = True
            self.late_obstacles = []
        self._lapse_left = self._swerve_left = 0
        return True

    def _predict(self, state: np.ndarray, steps: float) -> np.ndarray:
        """The driver's internal model: where the car will be ``steps`` ahead (constant velocity and turn rate)."""
        prev = self._prev_state if self._prev_state is not None else state
        self._prev_state = state
        if steps <= 0:
            return state
        yaw_rate = (state[2] - prev[2] + np.pi) % (2 * np.pi) - np.pi
        out = state.copy()
        out[:2] += state[3:5] * DT * steps
        out[2] += yaw_rate * steps
        return out

    def act(self, obs: dict, info: dict | None = None) -> np.ndarray:
        if self.plan is None:
            raise RuntimeError("HumanDriver.act() before reset(env)")
        cfg = self.config
        rng = self.rng
        t = self._step
        self._step += 1
        attentive = self._answer_alert(t, info)
        state = np.asarray(obs["state"], dtype=np.float64)
        seen = self._predict(state, cfg.reaction_delay * cfg.prediction)
        speed_scale = min(cfg.speed_scale, 1.0) if attentive else cfg.speed_scale
        steer, a_v, _ = self._expert.command(seen, self.plan, cfg.lookahead_scale, speed_scale)
        a = 1.0 / cfg.noise_tau * DT
        self._noise += -a * self._noise + cfg.steer_noise * np.sqrt(2 * a) * rng.standard_normal()
        self._queue.append(np.array([steer + self._noise, a_v]))
        decided = self._queue[0]
        if self._lapse_left == 0 and rng.random() < cfg.lapse_rate * DT and not attentive:
            self._lapse_left = max(int(round(rng.uniform(*cfg.lapse_duration) / DT)), 1)
            self.events.append((t, f"lapse {self._lapse_left} steps"))
        if self._swerve_left == 0 and rng.random() < cfg.swerve_rate * DT and not attentive:
            self._swerve_left = max(int(round(cfg.swerve_duration / DT)), 1)
            self._swerve_dir = float(rng.choice([-1.0, 1.0]))
            self.events.append((t, f"swerve {'right' if self._swerve_dir > 0 else 'left'}"))
        if self._lapse_left > 0:
            self._lapse_left -= 1
            out = self._last.copy()
            if cfg.lapse_drift > 0:
                out[0] += cfg.lapse_drift * np.sqrt(DT) * rng.standard_normal()
        else:
            out = decided.copy()
        if self._swerve_left > 0:
            self._swerve_left -= 1
            out[0] += self._swerve_dir * cfg.swerve_magnitude
        out = np.clip(out, -1.0, 1.0)
        self._last = out
        return out.astype(np.float32)
