"""Learned components besides the denoiser: the visual autoencoder and the observation encoder."""

from dsafe_agents.models.encoder import EncoderConfig, VisualAutoencoder
from dsafe_agents.models.obs_encoder import ObservationEncoder

__all__ = ["EncoderConfig", "ObservationEncoder", "VisualAutoencoder"]
