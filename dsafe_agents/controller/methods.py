"""Handover methods: one strategy object per method of Table III (paper Sec. IV-C), plus two references.

* ``diffusion_safe``: guided copilot + partial diffusion with the ρ ramp (the paper's method);
* ``no_guidance``: the same with the copilot's prior alone (λ0 = 0, no smoothness; one candidate, no
  certificate);
* ``hard_switch``: ρ jumps 0 → 1 at the trigger and back at the release;
* ``simple_blend``: ``a = k a^H + (1 - k) a^C``, the guided copilot's action at ρ = 1, ``k = 1 - ρ``
  falling over the ramp;
* ``human_only``: the human drives; the trigger still scores and reports when assistance would have come;
* ``copilot_only``: the guided copilot drives from the first step.

A method decides its authority schedule, the ρ its copilot plans are diffused from, the guidance and
selection it plans with, and how the executed action is made from the human's and the copilot's.
A new method is a subclass registered in :data:`METHODS`.
"""

from __future__ import annotations

from dataclasses import replace
from typing import ClassVar

import numpy as np

from dsafe_agents.controller.authority import (
    AuthorityConfig,
    AuthoritySchedule,
    CopilotSchedule,
    InstantSchedule,
    ShadowSchedule,
)
from dsafe_agents.controller.selection import SelectionConfig
from dsafe_agents.guidance import GuidanceConfig


class Method:
    """A handover method; the base class ramps ρ and partially diffuses the human plan."""

    name: ClassVar[str]
    schedule_class: ClassVar[type[AuthoritySchedule]] = AuthoritySchedule
    assists: ClassVar[bool] = True  # whether the copilot ever plans
    partial: ClassVar[bool] = True  # whether copilot plans start from the partially noised human plan
    escalates: ClassVar[bool] = False  # whether the certificate may raise ρ above the ramp

    def schedule(self, config: AuthorityConfig, t_exec: int) -> AuthoritySchedule:
        """The authority schedule this method follows."""
        return self.schedule_class(config, t_exec)

    def plan_rho(self, rho: float) -> float:
        """The ρ of the copilot's plan given the schedule's ρ (1 for methods that do not partially diffuse)."""
        return rho if self.partial else 1.0

    def guidance(self, config: GuidanceConfig) -> GuidanceConfig:
        """The guidance this method plans with."""
        return config

    def selection(self, config: SelectionConfig) -> SelectionConfig:
        """The plan selection this method uses."""
        return config if self.escalates else replace(config, escalate=False)

    def execute(self, human: np.ndarray, copilot: np.ndarray, rho: float) -> np.ndarray:
        """The executed action from the human's command and the copilot plan's action (never a mix here)."""
        return copilot


class DiffusionSafe(Method):
    """The paper's method: guided copilot and partial diffusion over the ρ ramp, with escalation of ρ."""

    name = "diffusion_safe"
    escalates = True


class NoGuidance(Method):
    """Partial diffusion with the copilot's prior alone: no guidance term, one candidate, no certificate."""

    name = "no_guidance"

    def guidance(self, config: GuidanceConfig) -> GuidanceConfig:
        return GuidanceConfig.off()

    def selection(self, config: SelectionConfig) -> SelectionConfig:
        return replace(config, candidates=1, escalate=False)


class HardSwitch(Method):
    """ρ jumps 0 → 1 (the paper's "w/o partial diffusion")."""

    name = "hard_switch"
    schedule_class = InstantSchedule
    partial = False


class SimpleBlend(Method):
    """Action-level blending ``a = k a^H + (1 - k) a^C`` with ``k = 1 - ρ`` (Sec. IV-C)."""

    name = "simple_blend"
    partial = False

    def execute(self, human: np.ndarray, copilot: np.ndarray, rho: float) -> np.ndarray:
        k = 1.0 - rho  # the human's weight falls as ρ rises
        return k * human + (1.0 - k) * copilot


class HumanOnly(Method):
    """The human drives; the trigger is still evaluated and reported."""

    name = "human_only"
    schedule_class = ShadowSchedule
    assists = False


class CopilotOnly(Method):
    """The guided copilot drives from the first step."""

    name = "copilot_only"
    schedule_class = CopilotSchedule
    partial = False


METHODS: dict[str, type[Method]] = {
    cls.name: cls for cls in (DiffusionSafe, NoGuidance, HardSwitch, SimpleBlend, HumanOnly, CopilotOnly)
}
HANDOVER_METHODS = ("diffusion_safe", "no_guidance", "hard_switch", "simple_blend")


def make_method(name: str) -> Method:
    """The method called ``name`` (a key of :data:`METHODS`)."""
    if name not in METHODS:
        raise ValueError(f"method must be one of {tuple(METHODS)}, got {name!r}")
    return METHODS[name]()
