"""The visual autoencoder of Sec. II-C / II-G: a 96×96 RGB patch ↦ latent z ∈ R^128.

Trained with an MSE reconstruction loss (:func:`dsafe_agents.training.encoder.train_encoder`);
only the encoder is used afterwards, as visual conditioning of both diffusion models.
``encode`` takes the environment's uint8 images directly and is cheap enough to run once
per control step.
"""

from __future__ import annotations

import hashlib
import os
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch
from torch import nn

from dsafe_agents.models.checkpoint import load_checkpoint, save_checkpoint

ENCODER_FORMAT = "dsafe-visual-encoder"
ENCODER_FORMAT_VERSION = 1
IMAGE_SHAPE = (96, 96, 3)


@dataclass(frozen=True)
class EncoderConfig:
    """Architecture of the autoencoder.

    Attributes:
        latent_dim: size of z (paper: 128).
        channels: channels of the four stride-2 convolutions (96 → 48 → 24 → 12 → 6 pixels).
    """

    latent_dim: int = 128
    channels: tuple[int, int, int, int] = (16, 32, 64, 64)

    def __post_init__(self) -> None:
        object.__setattr__(self, "channels", tuple(int(c) for c in self.channels))
        if self.latent_dim < 1:
            raise ValueError(f"latent_dim must be >= 1, got {self.latent_dim!r}")
        if len(self.channels) != 4 or any(c < 1 for c in self.channels):
            raise ValueError(f"channels must be 4 positive ints, got {self.channels!r}")


def images_to_tensor(images: np.ndarray | torch.Tensor) -> torch.Tensor:
    """uint8 images ``(B, 96, 96, 3)`` or ``(96, 96, 3)`` → float ``(B, 3, 96, 96)`` in [0, 1]."""
    x = torch.as_tensor(images)
    if x.ndim == 3:
        x = x.unsqueeze(0)
    if x.ndim != 4 or tuple(x.shape[1:]) != IMAGE_SHAPE:
        raise ValueError(f"expected images of shape (B, 96, 96, 3) or (96, 96, 3), got {tuple(x.shape)}")
    if x.dtype == torch.uint8:
        x = x.float() / 255.0
    else:
        x = x.float()
    return x.permute(0, 3, 1, 2)


class VisualAutoencoder(nn.Module):
    """Convolutional autoencoder; ``encode(images) -> (B, latent_dim)``, ``forward`` reconstructs."""

    def __init__(self, config: EncoderConfig | None = None) -> None:
        super().__init__()
        cfg = self.config = config or EncoderConfig()
        c = cfg.channels
        layers: list[nn.Module] = []
        c_prev = 3
        for ci in c:
            layers += [nn.Conv2d(c_prev, ci, 4, stride=2, padding=1), nn.ReLU()]
            c_prev = ci
        self.enc_conv = nn.Sequential(*layers)
        self.enc_fc = nn.Linear(c[3] * 36, cfg.latent_dim)
        self.dec_fc = nn.Linear(cfg.latent_dim, c[3] * 36)
        dec: list[nn.Module] = []
        for ci, co in zip((c[3], c[2], c[1], c[0]), (c[2], c[1], c[0], 3), strict=True):
            dec += [nn.ConvTranspose2d(ci, co, 4, stride=2, padding=1), nn.ReLU()]
        dec[-1] = nn.Sigmoid()
        self.dec_conv = nn.Sequential(*dec)

    def encode_tensor(self, x: torch.Tensor) -> torch.Tensor:
        """Float images ``(B, 3, 96, 96)`` in [0, 1] → z ``(B, latent_dim)``."""
        return self.enc_fc(self.enc_conv(x).flatten(1))

    def decode(self, z: torch.Tensor) -> torch.Tensor:
        """z ``(B, latent_dim)`` → reconstruction ``(B, 3, 96, 96)`` in [0, 1]."""
        return self.dec_conv(self.dec_fc(z).view(z.shape[0], self.config.channels[3], 6, 6))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.decode(self.encode_tensor(x))

    @torch.no_grad()
    def encode(self, images: np.ndarray | torch.Tensor, batch_size: int = 512) -> torch.Tensor:
        """uint8 images ``(B, 96, 96, 3)`` (or one ``(96, 96, 3)``) → latents ``(B, latent_dim)`` float32, on the
        images' device (the CPU for numpy images) wherever the network runs."""
        x = images_to_tensor(images)
        dev = next(self.parameters()).device
        was = self.training
        if was:  # switching modes walks every submodule: a millisecond per control step when done needlessly
            self.eval()
        out = torch.cat([self.encode_tensor(x[i : i + batch_size].to(dev)) for i in range(0, x.shape[0], batch_size)])
        if was:
            self.train()
        return out.to(x.device)

    def fingerprint(self) -> str:
        """A sha1 of the weights: the same encoder, standalone or embedded in a policy, has one fingerprint (the
        latent cache's key; the observation history encodes each image once per fingerprint)."""
        h = hashlib.sha1()
        for k, v in sorted(self.state_dict().items()):
            h.update(k.encode())
            h.update(v.detach().cpu().contiguous().numpy().tobytes())
        return h.hexdigest()

    def to_payload(self, train_info: dict[str, Any] | None = None) -> dict[str, Any]:
        """The checkpoint dict (plain config + tensors), also embedded in policy checkpoints."""
        return {
            "format": ENCODER_FORMAT,
            "format_version": ENCODER_FORMAT_VERSION,
            "config": {"latent_dim": self.config.latent_dim, "channels": list(self.config.channels)},
            "state_dict": {k: v.detach().cpu().clone() for k, v in self.state_dict().items()},
            "train_info": dict(train_info or {}),
        }

    @classmethod
    def from_payload(cls, payload: dict[str, Any], source: str = "<payload>") -> VisualAutoencoder:
        """Rebuild from :meth:`to_payload`'s dict; ``source`` names the file in errors."""
        if payload.get("format") != ENCODER_FORMAT or payload.get("format_version") != ENCODER_FORMAT_VERSION:
            raise ValueError(
                f"{source}: not a {ENCODER_FORMAT} v{ENCODER_FORMAT_VERSION} payload "
                f"(got {payload.get('format')!r} v{payload.get('format_version')!r})"
            )
        model = cls(EncoderConfig(**payload["config"]))
        try:
            model.load_state_dict(payload["state_dict"])
        except RuntimeError as e:
            raise ValueError(f"{source}: encoder weights do not match its config: {e}") from e
        model.train_info = dict(payload.get("train_info", {}))
        return model.eval()

    def save(self, path: str | os.PathLike, train_info: dict[str, Any] | None = None) -> Path:
        """Atomic save (temp file + rename)."""
        return save_checkpoint(self.to_payload(train_info), path)

    @classmethod
    def load(cls, path: str | os.PathLike) -> VisualAutoencoder:
        """Load a checkpoint written by :meth:`save` (``torch.load(weights_only=True)``)."""
        payload = load_checkpoint(path, ENCODER_FORMAT, ENCODER_FORMAT_VERSION)
        return cls.from_payload(payload, str(path))

    def config_dict(self) -> dict[str, Any]:
        return asdict(self.config)
