"""Agents of diffusion-safe: drivers, diffusion evaluator and copilot, guidance, the shared-autonomy wrapper.

``from dsafe_agents import SharedAutonomyWrapper, SharedAutonomyConfig`` imports the
wrapper lazily, so that importing the package (and ``dsafe --help``) stays light.
"""

__version__ = "0.1.0"
__all__ = ["SharedAutonomyConfig", "SharedAutonomyWrapper"]


def __getattr__(name: str):
    if name in __all__:
        from dsafe_agents import wrapper

        return getattr(wrapper, name)
    raise AttributeError(f"module 'dsafe_agents' has no attribute {name!r}")
