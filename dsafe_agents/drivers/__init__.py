"""Drivers: anything that maps an observation (and info) to an action ``[steer, longitudinal]``."""

from dsafe_agents.drivers.centerline import CenterlineDriver

__all__ = ["CenterlineDriver"]
