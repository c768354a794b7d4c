"""Drivers: anything that maps an observation (and info) to an action ``[steer, longitudinal]``.

See :mod:`dsafe_agents.drivers.base` for the interface and ``docs/drivers.md``
for the drivers' measured profiles.
"""

from dsafe_agents.drivers.base import CallableDriver, Driver, StaticMap, as_driver, check_action, driver_name
from dsafe_agents.drivers.centerline import CenterlineDriver
from dsafe_agents.drivers.expert import ExpertConfig, ExpertDriver
from dsafe_agents.drivers.human import PRESETS, HumanConfig, HumanDriver, preset
from dsafe_agents.drivers.planning import PlanConfig
from dsafe_agents.drivers.registry import driver_specs, make_driver

__all__ = [
    "PRESETS",
    "CallableDriver",
    "CenterlineDriver",
    "Driver",
    "ExpertConfig",
    "ExpertDriver",
    "HumanConfig",
    "HumanDriver",
    "PlanConfig",
    "StaticMap",
    "as_driver",
    "check_action",
    "driver_name",
    "driver_specs",
    "make_driver",
    "preset",
]
