"""Agents of diffusion-safe: drivers, diffusion evaluator and copilot, guidance, the shared-autonomy controller.

``from dsafe_agents import SharedAutonomyWrapper, SharedAutonomyController, SharedAutonomyConfig`` imports
them lazily, so that importing the package (and ``dsafe --help``) stays light.
"""

__version__ = "0.1.0"
__all__ = ["SharedAutonomyConfig", "SharedAutonomyController", "SharedAutonomyWrapper"]


def __getattr__(name: str):
    if name == "SharedAutonomyWrapper":
        from dsafe_agents.wrapper import SharedAutonomyWrapper

        return SharedAutonomyWrapper
    if name in __all__:
        from dsafe_agents import controller

        return getattr(controller, name)
    raise AttributeError(f"module 'dsafe_agents' has no attribute {name!r}")
