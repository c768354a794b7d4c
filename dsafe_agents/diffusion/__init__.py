"""Diffusion machinery: the cosine schedule, the DDPM forward/reverse steps, the samplers and the 1-D U-Net ε_θ."""

from dsafe_agents.diffusion.process import (
    epsilon_loss,
    posterior_mean,
    q_sample,
    q_step,
    reverse_step,
    tweedie_x0,
)
from dsafe_agents.diffusion.sampler import DDIMSampler, DDPMSampler, Sampler, SamplerConfig
from dsafe_agents.diffusion.schedule import CosineSchedule, ScheduleConfig
from dsafe_agents.diffusion.unet import ConditionalUnet1D, UNetConfig

__all__ = [
    "CosineSchedule",
    "ConditionalUnet1D",
    "DDIMSampler",
    "DDPMSampler",
    "Sampler",
    "SamplerConfig",
    "ScheduleConfig",
    "UNetConfig",
    "epsilon_loss",
    "posterior_mean",
    "q_sample",
    "q_step",
    "reverse_step",
    "tweedie_x0",
]
