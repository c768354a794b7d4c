"""Styled experts: the expert's path follower with a driving style drawn per episode, for a broad D_copilot.

Partial diffusion (Alg. 1) keeps the part of the human's plan that the copilot's
learned distribution can explain. A copilot trained on one deterministic expert
has a distribution that is nearly a point for each observation, so from ρ = 0.3
its reverse chain returns the expert's action whatever the human commanded,
and partial diffusion is no closer to the human than a hard switch. The paper's D_copilot is many safe human
demonstrations; this driver stands in for them: every episode draws a style
(how fast relative to the expert's profile, how far it looks ahead, how hard it
brakes, how much it wanders in its lane) and the target speed changes every few
seconds, so the data holds throttle and braking transients the plain expert
never shows. Curated with ``--only-safe``, its episodes are all safe driving.

A ``(style, seed)`` pair always drives the same way.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass, replace
from typing import Any

import numpy as np

from dsafe_agents.drivers.base import StaticMap
from dsafe_agents.drivers.expert import ExpertConfig, ExpertDriver
from dsafe_agents.drivers.planning import Plan
from dsafe_env.kinematics import CONTROL_PERIOD as DT


def _check_range(name: str, lo_hi: tuple[float, float], lower: float = 0.0, strict: bool = False) -> None:
    lo, hi = lo_hi
    bad_lo = lo <= lower if strict else lo < lower
    if not (np.isfinite(lo) and np.isfinite(hi)) or bad_lo or lo > hi:
        bound = f"> {lower}" if strict else f">= {lower}"
        raise ValueError(f"StyleConfig.{name} must be a (min, max) pair with {bound} <= min <= max, got {lo_hi!r}")


@dataclass
class StyleConfig:
    """The ranges a styled expert's style is drawn from (uniformly, once per episode unless stated).

    Attributes:
        speed_scale: multiplies the expert's speed profile; redrawn every ``speed_hold`` seconds, so
            the car speeds up and brakes within an episode.
        speed_hold: seconds a drawn speed factor is held.
        lookahead_scale: multiplies the pure-pursuit look-ahead (shorter: tighter lines, longer: cuts bends).
        brake_gain: the speed loop's brake per unit/s of excess speed (the expert's 0.03 brakes gently).
        steer_noise: stationary std of a slow (Ornstein-Uhlenbeck) steering wander: lane position varies.
        noise_tau: correlation time of that wander (s).
        expert: the underlying path follower (its ``brake_gain`` is replaced by the drawn one).
    """

    speed_scale: tuple[float, float] = (0.65, 1.2)
    speed_hold: tuple[float, float] = (2.0, 6.0)
    lookahead_scale: tuple[float, float] = (0.8, 1.2)
    brake_gain: tuple[float, float] = (0.03, 0.15)
    steer_noise: tuple[float, float] = (0.0, 0.03)
    noise_tau: tuple[float, float] = (0.5, 1.5)
    expert: ExpertConfig | None = None

    def __post_init__(self) -> None:
        if isinstance(self.expert, dict):
            self.expert = ExpertConfig(**self.expert)
        for name in ("speed_scale", "speed_hold", "lookahead_scale", "brake_gain", "noise_tau"):
            _check_range(name, getattr(self, name), strict=True)
        _check_range("steer_noise", self.steer_noise)


class StyledExpertDriver:
    """The expert with a per-episode driving style (:class:`StyleConfig`); ``make_driver("expert:styled")``."""

    name = "expert:styled"

    def __init__(self, config: StyleConfig | None = None, **overrides: Any) -> None:
        base = config or StyleConfig()
        self.config = replace(base, **overrides) if overrides else base
        self.plan: Plan | None = None
        self.style: dict[str, float] = {}

    def params(self) -> dict:
        """The driver's parameters (stored in datasets): the ranges, not one episode's draw."""
        return asdict(self.config)

    def reset(self, env: Any, seed: int | None = None) -> None:
        cfg = self.config
        self.rng = np.random.default_rng(None if seed is None else [int(seed), 0x535459])  # "STY"
        draw = lambda lo_hi: float(self.rng.uniform(*lo_hi))  # noqa: E731
        self.style = {"lookahead_scale": draw(cfg.lookahead_scale), "brake_gain": draw(cfg.brake_gain),
                      "steer_noise": draw(cfg.steer_noise), "noise_tau": draw(cfg.noise_tau)}
        self._expert = ExpertDriver(replace(cfg.expert or ExpertConfig(), brake_gain=self.style["brake_gain"]))
        self.map = StaticMap.from_env(env)
        self.plan = Plan(self.map, self._expert.config.plan)
        self._noise = 0.0
        self._speed_left = 0
        self._speed_scale = 1.0

    def act(self, obs: dict, info: dict | None = None) -> np.ndarray:
        if self.plan is None:
            raise RuntimeError("StyledExpertDriver.act() before reset(env)")
        if self._speed_left <= 0:
            self._speed_scale = float(self.rng.uniform(*self.config.speed_scale))
            self._speed_left = max(int(round(self.rng.uniform(*self.config.speed_hold) / DT)), 1)
        self._speed_left -= 1
        state = np.asarray(obs["state"], dtype=np.float64)
        steer, a_v, _ = self._expert.command(state, self.plan, self.style["lookahead_scale"], self._speed_scale)
        a = DT / self.style["noise_tau"]
        self._noise += -a * self._noise + self.style["steer_noise"] * np.sqrt(2 * a) * self.rng.standard_normal()
        return np.clip(np.array([steer + self._noise, a_v], dtype=np.float32), -1.0, 1.0)
