"""Drivers by name, as the command line spells them: ``expert``, ``human:<preset>``, ``centerline``, ``sb3:<path>``,
``keyboard``, ``joystick``."""

from __future__ import annotations

from typing import Any


def driver_specs() -> list[str]:
    """The names :func:`make_driver` understands (``sb3:<path.zip>`` aside)."""
    from dsafe_agents.drivers.human import PRESETS

    return ["expert", "expert:styled", "centerline", "keyboard", "joystick"] + [f"human:{k}" for k in PRESETS]


def make_driver(spec: str) -> Any:
    """Build a driver from its name (see :func:`driver_specs`; ``sb3:PATH`` loads a saved SB3 model).

    Raises:
        ValueError: an unknown name or preset.
    """
    if not isinstance(spec, str) or not spec:
        raise ValueError(f"driver spec must be a non-empty string, got {spec!r}")
    kind, _, arg = spec.partition(":")
    if kind == "expert" and not arg:
        from dsafe_agents.drivers.expert import ExpertDriver

        return ExpertDriver()
    if kind == "expert" and arg == "styled":
        from dsafe_agents.drivers.styled import StyledExpertDriver

        return StyledExpertDriver()
    if kind == "centerline" and not arg:
        from dsafe_agents.drivers.centerline import CenterlineDriver

        return CenterlineDriver()
    if kind == "human":
        from dsafe_agents.drivers.human import HumanDriver

        return HumanDriver(arg or "average")
    if kind == "sb3" and arg:
        from dsafe_agents.drivers.sb3 import SB3Driver

        return SB3Driver.load(arg)
    if kind == "keyboard" and not arg:
        from dsafe_agents.drivers.manual import KeyboardDriver

        return KeyboardDriver()
    if kind == "joystick" and not arg:
        from dsafe_agents.drivers.manual import JoystickDriver

        return JoystickDriver()
    raise ValueError(f"unknown driver {spec!r}; expected one of {driver_specs()} or sb3:PATH.zip")
