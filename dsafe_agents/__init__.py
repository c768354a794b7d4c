"""Agents of diffusion-safe: drivers, diffusion evaluator and copilot, guidance, the shared-autonomy wrapper."""

__version__ = "0.1.0"
