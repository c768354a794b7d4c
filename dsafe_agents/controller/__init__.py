"""The gym-free shared-autonomy controller and its parts (paper Sec. II-A, II-E).

* :mod:`~dsafe_agents.controller.history`: the observation and action windows;
* :mod:`dsafe_agents.trigger`: when assistance starts;
* :mod:`~dsafe_agents.controller.authority`: the ρ ramp and hand-back;
* :mod:`~dsafe_agents.controller.methods`: one strategy per handover method;
* :mod:`~dsafe_agents.controller.selection`: the human plan and the certified copilot plan;
* :mod:`~dsafe_agents.controller.controller`: the loop that composes them.
"""

from dsafe_agents.controller.config import RuntimeConfig, SharedAutonomyConfig
from dsafe_agents.controller.controller import AssistInfo, Decision, SharedAutonomyController
from dsafe_agents.controller.methods import HANDOVER_METHODS, METHODS

__all__ = ["HANDOVER_METHODS", "METHODS", "AssistInfo", "Decision", "RuntimeConfig", "SharedAutonomyConfig",
           "SharedAutonomyController"]
