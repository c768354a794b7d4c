"""The common frame of the baseline policies (Sec. IV-B): same windows, normalisation, ``sample`` and checkpoints.

A baseline is a drop-in replacement for the diffusion backbone of the evaluator (Eq. 1) or the
copilot (Eq. 2): it takes exactly the observation windows documented in :mod:`dsafe_agents.policy`
(``state``, ``latent`` or ``image``, ``past_action``), normalises them with the same
:class:`~dsafe_agents.policy.Normalizer` (the window validation and normalisation methods are
*the diffusion policy's own*, bound here, not re-implemented), and exposes ``config``,
``sample(obs_window, action_window=None, n, generator) -> (n, t_pred, 2)`` in real action units,
``loss(batch)``, ``save`` / ``load``. It has no diffusion chain (no ``schedule``, ``denoise``), so
partial diffusion and safety guidance (Sec. II-E, Eq. 12) do not apply to it: the paper compares
the baselines on component metrics only (Tables IV, V).
"""

from __future__ import annotations

import os
from collections.abc import Mapping
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any, ClassVar

import torch
from torch import nn

from dsafe_agents.models.checkpoint import load_checkpoint, save_checkpoint
from dsafe_agents.models.encoder import VisualAutoencoder
from dsafe_agents.policy import ACTION_DIM, DiffusionPolicy, Normalizer, WindowFeatures

BASELINE_FORMAT = "dsafe-baseline-policy"
BASELINE_FORMAT_VERSION = 1
ROLES = ("evaluator", "copilot")


def _positive_int(name: str, v: Any) -> None:
    if isinstance(v, bool) or not isinstance(v, int) or v < 1:
        raise ValueError(f"{name} must be an integer >= 1, got {v!r}")


@dataclass(frozen=True)
class BaselineConfig(WindowFeatures):
    """Role, windows and ablation switches shared by the baselines (the fields of ``PolicyConfig`` they use).

    Attributes:
        role: ``"evaluator"`` (predicts the human plan, Eq. 1) or ``"copilot"`` (expert plan, Eq. 2).
        t_obs: observation-history length (evaluator 20, copilot 10 in the paper).
        t_pred: predicted plan length (evaluator 30, copilot 15).
        use_position: condition on the planar position p.
        use_vision: condition on the visual latent z.
        use_action_history: condition on the past human actions (evaluator only; must be False for a copilot).
        latent_dim: size of z (must match the embedded encoder).
    """

    role: str = "evaluator"
    t_obs: int = 20
    t_pred: int = 30
    use_position: bool = True
    use_vision: bool = True
    use_action_history: bool = True
    latent_dim: int = 128

    def __post_init__(self) -> None:
        if self.role not in ROLES:
            raise ValueError(f"role must be one of {ROLES}, got {self.role!r}")
        for name in ("t_obs", "t_pred", "latent_dim"):
            _positive_int(name, getattr(self, name))
        if self.role == "copilot" and self.use_action_history:
            raise ValueError("a copilot conditions on observations only (Eq. 2): use_action_history must be False")

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)


class BaselinePolicy(nn.Module):
    """Base of :class:`~dsafe_agents.baselines.LSTMGMM` and :class:`~dsafe_agents.baselines.BehaviorTransformer`.

    Subclasses define ``KIND``, ``CONFIG_CLS``, :meth:`_build`, :meth:`_loss_normalized`
    (NLL / focal + offset loss on normalised plans) and :meth:`_sample_normalized`.
    """

    KIND: ClassVar[str] = "baseline"
    CONFIG_CLS: ClassVar[type[BaselineConfig]] = BaselineConfig
    _REGISTRY: ClassVar[dict[str, type[BaselinePolicy]]] = {}

    # The diffusion policy's window validation and normalisation, reused verbatim: they only read
    # ``self.config`` (t_obs, use_position, use_vision, use_action_history, latent_dim), ``self.encoder``
    # and the Normalizer buffers, which a baseline has in the same form.
    set_stats = DiffusionPolicy.set_stats
    stats = DiffusionPolicy.stats
    normalize_actions = DiffusionPolicy.normalize_actions
    unnormalize_actions = DiffusionPolicy.unnormalize_actions
    _window = DiffusionPolicy._window
    _latent_window = DiffusionPolicy._latent_window

    def __init_subclass__(cls, **kw: Any) -> None:
        super().__init_subclass__(**kw)
        BaselinePolicy._REGISTRY[cls.KIND] = cls

    def __init__(
        self, config: BaselineConfig | None = None, stats: Normalizer | None = None,
        encoder: VisualAutoencoder | None = None,
    ) -> None:
        super().__init__()
        cfg = self.config = config if config is not None else self.CONFIG_CLS()
        if type(cfg) is not self.CONFIG_CLS:
            raise ValueError(f"{type(self).__name__} needs a {self.CONFIG_CLS.__name__}, got {type(cfg).__name__}")
        if encoder is not None and encoder.config.latent_dim != cfg.latent_dim:
            raise ValueError(f"encoder latent_dim {encoder.config.latent_dim} != config latent_dim {cfg.latent_dim}")
        if encoder is not None:
            encoder.eval().requires_grad_(False)  # frozen, trained separately (Sec. II-G)
        self.encoder = encoder
        self.set_stats(stats if stats is not None else Normalizer.identity(cfg.latent_dim))
        self._build()
        self.train_info: dict[str, Any] = {}

    # ------------------------------------------------------------- subclass API
    def _build(self) -> None:
        raise NotImplementedError

    def _loss_normalized(self, feats: torch.Tensor, x0: torch.Tensor) -> torch.Tensor:
        """Training loss for features ``(B, t_obs, F)`` and normalised target plans ``(B, t_pred, 2)``."""
        raise NotImplementedError

    def _sample_normalized(self, feats: torch.Tensor, n: int, generator: torch.Generator | None) -> torch.Tensor:
        """``n`` normalised plans per window: ``(B, n, t_pred, 2)``."""
        raise NotImplementedError

    def fit_data(self, future_action: torch.Tensor, generator: torch.Generator | None = None) -> None:
        """Fit data-dependent parts on the training plans (real units ``(N, t_pred, 2)``), after the stats.

        Nothing for the LSTM-GMM; the k-means action bins for BET.
        """

    # --------------------------------------------------------------- public
    @property
    def role(self) -> str:
        return self.config.role

    def loss(self, batch: Mapping[str, Any], generator: torch.Generator | None = None) -> torch.Tensor:
        """Loss of a training batch (window keys plus ``future_action (B, t_pred, 2)``), like the diffusion policy."""
        feats, _ = self._window(batch)
        x0 = self.normalize_actions(batch["future_action"])
        if x0.shape[1:] != (self.config.t_pred, ACTION_DIM):
            raise ValueError(f"future_action: expected (B, {self.config.t_pred}, 2), got {tuple(x0.shape)}")
        return self._loss_normalized(feats, x0)

    @torch.no_grad()
    def sample(
        self, obs_window: Mapping[str, Any], action_window: Any = None, n: int = 15,
        generator: torch.Generator | None = None,
    ) -> torch.Tensor:
        """Draw ``n`` plans in real action units: ``(n, t_pred, 2)``, or ``(B, n, t_pred, 2)`` for batched windows."""
        if isinstance(n, bool) or int(n) != n or n < 1:
            raise ValueError(f"n must be an integer >= 1, got {n!r}")
        feats, batched = self._window(obs_window, action_window)
        x = self._sample_normalized(feats, int(n), generator).clamp(-1, 1)
        a = self.unnormalize_actions(x)
        return a if batched else a[0]

    # ----------------------------------------------------------- checkpoints
    def _trainable_modules(self) -> dict[str, nn.Module]:
        return {name: m for name, m in self.named_children() if name != "encoder"}

    def to_payload(self) -> dict[str, Any]:
        return {
            "format": BASELINE_FORMAT,
            "format_version": BASELINE_FORMAT_VERSION,
            "kind": self.KIND,
            "config": self.config.to_dict(),
            "state": {
                k: v.detach().cpu().clone() for k, v in self.state_dict().items() if not k.startswith("encoder.")
            },
            "stats": self.stats.to_dict(),
            "encoder": None if self.encoder is None else self.encoder.to_payload(),
            "train_info": dict(self.train_info),
        }

    def save(self, path: str | os.PathLike) -> Path:
        """Write the checkpoint atomically (temp file + rename)."""
        return save_checkpoint(self.to_payload(), path)

    @classmethod
    def load(cls, path: str | os.PathLike) -> BaselinePolicy:
        """Load with ``torch.load(weights_only=True)``; ValueError naming the file for a wrong/damaged file."""
        payload = load_checkpoint(path, BASELINE_FORMAT, BASELINE_FORMAT_VERSION)
        kind = payload.get("kind")
        target = cls if cls is not BaselinePolicy else BaselinePolicy._REGISTRY.get(kind)
        if target is None or kind != target.KIND:
            raise ValueError(f"{path}: is a {kind!r} checkpoint, expected {cls.KIND!r}")
        try:
            config = target.CONFIG_CLS.from_dict(payload["config"])
            enc = payload.get("encoder")
            encoder = None if enc is None else VisualAutoencoder.from_payload(enc, f"{path} (embedded encoder)")
            model = target(config, Normalizer.from_dict(payload["stats"]), encoder)
            missing, unexpected = model.load_state_dict(payload["state"], strict=False)
            missing = [k for k in missing if not k.startswith("encoder.")]
            if missing or unexpected:
                raise RuntimeError(f"missing {missing}, unexpected {unexpected}")
        except (KeyError, TypeError, RuntimeError) as e:
            raise ValueError(f"{path}: damaged {kind} checkpoint: {e}") from e
        model.train_info = dict(payload.get("train_info", {}))
        return model.eval()


def is_baseline_checkpoint(path: str | os.PathLike) -> bool:
    """Whether ``path`` holds a baseline (rather than a diffusion) checkpoint (reads it with weights_only=True)."""
    try:
        payload = torch.load(Path(path), map_location="cpu", weights_only=True)
    except Exception:
        return False
    return isinstance(payload, dict) and payload.get("format") == BASELINE_FORMAT
