"""The conditional diffusion policy shared by the evaluator and the copilot (Sec. II-C, II-D).

A policy is an observation encoder (MLP over the window, → conditioning ``C``) and a 1-D
U-Net ε_θ(C, x^k, k) over action plans ``(t_pred, 2)``, with the cosine schedule. Plans are
denoised in a normalised action space (each action dimension min-max scaled to [-1, 1] with
the training data's range); :meth:`DiffusionPolicy.sample` returns real action units.

**Observation window** (what ``sample`` / ``encode_condition`` take): a mapping with

* ``"state"``: ``(t_obs, 5)`` env states ``[x, y, theta, vx, vy]`` for steps ``t-t_obs+1 .. t``;
* ``"latent"``: ``(t_obs, latent_dim)`` visual latents z of the same steps (from
  :meth:`dsafe_agents.models.encoder.VisualAutoencoder.encode`), or instead ``"image"``:
  ``(t_obs, 96, 96, 3)`` uint8, encoded with the policy's embedded encoder; not needed
  when ``use_vision=False``;
* ``"past_action"``: ``(t_obs, 2)`` the human actions ``a_{t-t_obs} .. a_{t-1}`` (evaluator
  only; may also be passed as ``action_window``).

Every array may carry a leading batch dimension ``B``; numpy arrays or tensors. Per step the
model sees the state features ``[x, y, cos θ, sin θ, vx, vy]`` (``[cos θ, sin θ, vx, vy]``
without position: θ enters as cos/sin so that the ±π wrap is no jump) z-scored with training
statistics, the z-scored latent and the normalised past action.
"""

from __future__ import annotations

import os
import warnings
from collections.abc import Mapping
from dataclasses import asdict, dataclass, field, fields
from pathlib import Path
from typing import Any, ClassVar

import numpy as np
import torch
from torch import nn

from dsafe_agents.diffusion.process import Guidance, coef_at, epsilon_loss
from dsafe_agents.diffusion.sampler import MAX_STEPS, DDIMSampler, DDPMSampler, Sampler
from dsafe_agents.diffusion.schedule import CosineSchedule
from dsafe_agents.diffusion.unet import ConditionalUnet1D, UNetConfig
from dsafe_agents.models.checkpoint import load_checkpoint, save_checkpoint
from dsafe_agents.models.encoder import VisualAutoencoder
from dsafe_agents.models.obs_encoder import ObservationEncoder

POLICY_FORMAT = "dsafe-diffusion-policy"
POLICY_FORMAT_VERSION = 1
STATE_DIM = 5
ACTION_DIM = 2


class WindowFeatures:
    """What a policy config's window switches imply, and a strict ``from_dict`` (shared with the baselines).

    Needs the fields ``use_position``, ``use_vision``, ``use_action_history`` and ``latent_dim``.
    """

    @property
    def state_feature_dim(self) -> int:
        """Per-step state features: [x, y, cos θ, sin θ, vx, vy], without x, y if not use_position."""
        return 6 if self.use_position else 4

    @property
    def feature_dim(self) -> int:
        """Per-step input width of the observation encoder: state features + latent + past action."""
        return (
            self.state_feature_dim
            + (self.latent_dim if self.use_vision else 0)
            + (ACTION_DIM if self.use_action_history else 0)
        )

    @classmethod
    def from_dict(cls, d: Mapping[str, Any]):
        unknown = set(d) - {f.name for f in fields(cls)}
        if unknown:
            raise ValueError(f"unknown {cls.__name__} fields: {sorted(unknown)}")
        return cls(**dict(d))


@dataclass(frozen=True)
class PolicyConfig(WindowFeatures):
    """Windows, ablation switches and architecture of a diffusion policy.

    Attributes:
        t_obs: observation-history length (steps at 10 Hz).
        t_pred: predicted plan length.
        use_position: condition on the planar position p (Tables I-II "w/o position" sets False).
        use_vision: condition on the visual latent z ("w/o vis." sets False).
        use_action_history: condition on the past human actions A^H_t (the evaluator, Eq. 1;
            "w/o action" sets False). The copilot never does (Eq. 2).
        latent_dim: size of the visual latent z (paper: 128).
        num_diffusion_steps: K (paper: 50).
        cond_dim: size of the conditioning vector C from the observation encoder.
        obs_hidden: hidden width of the observation-encoder MLP.
        obs_step_dim: width of the layer the observation encoder applies to each step before the MLP (0: none, the
            window flattened as it is; :class:`~dsafe_agents.models.obs_encoder.ObservationEncoder`).
        clip_sample: clamp the final plan to the training action range ([-1, 1] normalised).
        unet: the 1-D U-Net's architecture.
        distilled_steps: None for a model trained by ε-prediction (any chain samples it); for a few-step student
            (:mod:`dsafe_agents.training.distill`), the DDIM steps it was distilled for, 1..1000: its own chain
            (:attr:`DiffusionPolicy.sampler`). A student's U-Net predicts the clean plan, not ε
            (:meth:`DiffusionPolicy.noise_of_output`).
    """

    t_obs: int = 10
    t_pred: int = 15
    use_position: bool = True
    use_vision: bool = True
    use_action_history: bool = False
    latent_dim: int = 128
    num_diffusion_steps: int = 50
    cond_dim: int = 128
    obs_hidden: int = 256
    obs_step_dim: int = 0
    clip_sample: bool = True
    unet: UNetConfig = field(default_factory=UNetConfig)
    distilled_steps: int | None = None
    # what a checkpoint written before a field existed was trained with
    BEFORE_FIELD: ClassVar[dict[str, Any]] = {"obs_step_dim": 0}

    def __post_init__(self) -> None:
        for name in ("t_obs", "t_pred", "latent_dim", "num_diffusion_steps", "cond_dim", "obs_hidden"):
            v = getattr(self, name)
            if isinstance(v, bool) or int(v) != v or v < 1:
                raise ValueError(f"{name} must be an integer >= 1, got {v!r}")
        v = self.obs_step_dim
        if isinstance(v, bool) or not isinstance(v, int) or v < 0:
            raise ValueError(f"obs_step_dim must be an integer >= 0, got {v!r}")
        d = self.distilled_steps
        if d is not None and (isinstance(d, bool) or not isinstance(d, int) or not 1 <= d <= MAX_STEPS):
            raise ValueError(f"distilled_steps must be None or an integer in 1..{MAX_STEPS}, got {d!r}")
        if isinstance(self.unet, Mapping):
            object.__setattr__(self, "unet", UNetConfig(**self.unet))

    def to_dict(self) -> dict[str, Any]:
        d = asdict(self)
        d["unet"]["channels"] = list(d["unet"]["channels"])
        return d

    @classmethod
    def from_dict(cls, d: Mapping[str, Any]):
        return super().from_dict({**cls.BEFORE_FIELD, **d})


def own_chain(model: Any) -> Sampler | None:
    """A few-step student's own chain (``config.distilled_steps``, :mod:`dsafe_agents.training.distill`), or None
    for a model that any chain samples (the caller's configured sampler then does)."""
    config = getattr(model, "config", None)
    return model.sampler if getattr(config, "distilled_steps", None) is not None else None


def state_features(state: torch.Tensor, use_position: bool = True) -> torch.Tensor:
    """``(..., 5)`` ``[x, y, θ, vx, vy]`` → ``(..., 6)`` ``[x, y, cos θ, sin θ, vx, vy]`` (or ``(..., 4)``)."""
    th = state[..., 2:3]
    parts = [state[..., 0:2]] if use_position else []
    parts += [th.cos(), th.sin(), state[..., 3:5]]
    return torch.cat(parts, dim=-1)


@dataclass
class Normalizer:
    """Normalisation statistics, saved in every checkpoint.

    Attributes:
        action_min, action_max: ``(2,)`` per-dimension action range → [-1, 1].
        state_mean, state_std: ``(6,)`` z-score of the full state features ``[x, y, cos, sin, vx, vy]``.
        latent_mean, latent_std: ``(latent_dim,)`` z-score of the visual latents.
    """

    action_min: torch.Tensor
    action_max: torch.Tensor
    state_mean: torch.Tensor
    state_std: torch.Tensor
    latent_mean: torch.Tensor
    latent_std: torch.Tensor

    MIN_RANGE: ClassVar[float] = 1e-2
    MIN_STD: ClassVar[float] = 1e-3

    @classmethod
    def identity(cls, latent_dim: int = 128) -> Normalizer:
        """Actions in [-1, 1], features unscaled (a fresh, untrained policy)."""
        return cls(
            -torch.ones(ACTION_DIM),
            torch.ones(ACTION_DIM),
            torch.zeros(6),
            torch.ones(6),
            torch.zeros(latent_dim),
            torch.ones(latent_dim),
        )

    @classmethod
    def fit(cls, state: torch.Tensor, action: torch.Tensor, latent: torch.Tensor | None, latent_dim: int = 128):
        """Statistics from training data: ``state (N, 5)``, ``action (N, 2)``, ``latent (N, D)`` or None."""
        state = torch.as_tensor(state, dtype=torch.float32).reshape(-1, STATE_DIM)
        action = torch.as_tensor(action, dtype=torch.float32).reshape(-1, ACTION_DIM)
        if not (torch.isfinite(state).all() and torch.isfinite(action).all()):
            raise ValueError("training states/actions contain NaN or inf")
        f = state_features(state)
        amin, amax = action.min(0).values, action.max(0).values
        mid, half = (amin + amax) / 2, ((amax - amin) / 2).clamp(min=cls.MIN_RANGE / 2)
        if latent is None:
            lm, ls = torch.zeros(latent_dim), torch.ones(latent_dim)
        else:
            latent = torch.as_tensor(latent, dtype=torch.float32).reshape(-1, latent_dim)
            lm, ls = latent.mean(0), latent.std(0).clamp(min=cls.MIN_STD)
        return cls(mid - half, mid + half, f.mean(0), f.std(0).clamp(min=cls.MIN_STD), lm, ls)

    def to_dict(self) -> dict[str, torch.Tensor]:
        return {f.name: getattr(self, f.name).detach().cpu().float().clone() for f in fields(self)}

    @classmethod
    def from_dict(cls, d: Mapping[str, Any]) -> Normalizer:
        return cls(**{f.name: torch.as_tensor(d[f.name], dtype=torch.float32) for f in fields(cls)})


def _as_tensor(x: Any, name: str) -> torch.Tensor:
    if isinstance(x, torch.Tensor):
        return x
    try:
        return torch.as_tensor(np.asarray(x))
    except (TypeError, ValueError) as e:
        raise ValueError(f"{name}: cannot convert {type(x).__name__} to a tensor") from e


class DiffusionPolicy(nn.Module):
    """Conditional DDPM over action plans; subclassed by :class:`Evaluator` and :class:`Copilot`."""

    KIND: ClassVar[str] = "policy"
    CONFIG_CLS: ClassVar[type[PolicyConfig]] = PolicyConfig
    _REGISTRY: ClassVar[dict[str, type[DiffusionPolicy]]] = {}

    def __init_subclass__(cls, **kw: Any) -> None:
        super().__init_subclass__(**kw)
        DiffusionPolicy._REGISTRY[cls.KIND] = cls

    def __init__(
        self,
        config: PolicyConfig | None = None,
        stats: Normalizer | None = None,
        encoder: VisualAutoencoder | None = None,
    ) -> None:
        super().__init__()
        cfg = self.config = config if config is not None else self.CONFIG_CLS()
        if not isinstance(cfg, self.CONFIG_CLS):
            raise ValueError(f"{type(self).__name__} needs a {self.CONFIG_CLS.__name__}, got {type(cfg).__name__}")
        self.schedule = CosineSchedule(cfg.num_diffusion_steps)
        self.obs_encoder = ObservationEncoder(cfg.t_obs, cfg.feature_dim, cfg.cond_dim, cfg.obs_hidden,
                                              step_dim=cfg.obs_step_dim)
        self.unet = ConditionalUnet1D(ACTION_DIM, cfg.cond_dim, cfg.unet)
        if encoder is not None and encoder.config.latent_dim != cfg.latent_dim:
            raise ValueError(f"encoder latent_dim {encoder.config.latent_dim} != config latent_dim {cfg.latent_dim}")
        if encoder is not None:
            encoder.eval().requires_grad_(False)  # frozen: trained separately (Sec. II-G)
        self.encoder = encoder
        self.set_stats(stats if stats is not None else Normalizer.identity(cfg.latent_dim))
        self.train_info: dict[str, Any] = {}
        self._jit: dict[tuple, Any] | None = None
        self._onnx = False  # compile the traced calls for onnxruntime instead of torch.jit (enable_jit)
        # the paper's K-step chain, or a student's own; pass another to sample / denoise
        self.sampler: Sampler = DDPMSampler() if cfg.distilled_steps is None else DDIMSampler(cfg.distilled_steps)

    # ------------------------------------------------------------ normalisation
    def set_stats(self, stats: Normalizer) -> None:
        """Install normalisation statistics (as non-persistent buffers, so ``.to()`` moves them)."""
        if stats.latent_mean.shape != (self.config.latent_dim,):
            raise ValueError(
                f"latent stats of shape {tuple(stats.latent_mean.shape)}, expected ({self.config.latent_dim},)"
            )
        for k, v in stats.to_dict().items():
            self.register_buffer(k, v, persistent=False)

    @property
    def stats(self) -> Normalizer:
        return Normalizer(**{f.name: getattr(self, f.name) for f in fields(Normalizer)})

    def normalize_actions(self, a: torch.Tensor) -> torch.Tensor:
        """Real action units → normalised [-1, 1] (per-dimension min-max of the training data)."""
        a = torch.as_tensor(a, dtype=torch.float32)
        return 2 * (a - self.action_min) / (self.action_max - self.action_min) - 1

    def unnormalize_actions(self, x: torch.Tensor) -> torch.Tensor:
        """Normalised plans → real action units (inverse of :meth:`normalize_actions`)."""
        return (x + 1) / 2 * (self.action_max - self.action_min) + self.action_min

    # --------------------------------------------------------------- windows
    def _window(self, obs_window: Mapping[str, Any], action_window: Any = None) -> tuple[torch.Tensor, bool]:
        """Validate an observation window; return the normalised features ``(B, t_obs, F)`` and batchedness."""
        cfg = self.config
        if not isinstance(obs_window, Mapping) or "state" not in obs_window:
            raise ValueError("obs_window must be a mapping with at least a 'state' entry")
        state = _as_tensor(obs_window["state"], "state").float()
        batched = state.ndim == 3
        if not batched:
            state = state.unsqueeze(0)
        if state.ndim != 3 or state.shape[1:] != (cfg.t_obs, STATE_DIM):
            raise ValueError(
                f"state window: expected (t_obs={cfg.t_obs}, 5) or (B, {cfg.t_obs}, 5), got "
                f"{tuple(_as_tensor(obs_window['state'], 'state').shape)}"
            )
        b = state.shape[0]
        parts = [(state_features(state, True) - self.state_mean) / self.state_std]
        if not cfg.use_position:
            parts[0] = parts[0][..., 2:]
        if cfg.use_vision:
            parts.append(self._latent_window(obs_window, b, batched))
        if cfg.use_action_history:
            a = action_window if action_window is not None else obs_window.get("past_action")
            if a is None:
                raise ValueError(
                    "this model conditions on past actions: pass action_window or obs_window['past_action']"
                )
            a = _as_tensor(a, "past_action").float()
            a = a if batched else a.unsqueeze(0)
            if a.shape != (b, cfg.t_obs, ACTION_DIM):
                raise ValueError(f"past_action window: expected {(b, cfg.t_obs, ACTION_DIM)}, got {tuple(a.shape)}")
            parts.append(self.normalize_actions(a))
        names = ("state", "latent" if cfg.use_vision else "past_action", "past_action")
        for name, p in zip(names, parts, strict=False):
            if not torch.isfinite(p).all():
                raise ValueError(f"observation window: {name} contains NaN or inf")
        feats = torch.cat(parts, dim=-1)
        return feats, batched

    def _latent_window(self, obs_window: Mapping[str, Any], b: int, batched: bool) -> torch.Tensor:
        cfg = self.config
        if "latent" in obs_window:
            z = _as_tensor(obs_window["latent"], "latent").float()
            z = z if batched else z.unsqueeze(0)
            if z.shape != (b, cfg.t_obs, cfg.latent_dim):
                raise ValueError(f"latent window: expected {(b, cfg.t_obs, cfg.latent_dim)}, got {tuple(z.shape)}")
        elif "image" in obs_window:
            if self.encoder is None:
                raise ValueError("obs_window has 'image' but this policy has no visual encoder; pass 'latent'")
            img = _as_tensor(obs_window["image"], "image")
            img = img if batched else img.unsqueeze(0)
            if img.shape != (b, cfg.t_obs, 96, 96, 3):
                raise ValueError(f"image window: expected {(b, cfg.t_obs, 96, 96, 3)}, got {tuple(img.shape)}")
            z = self.encoder.encode(img.reshape(-1, 96, 96, 3)).reshape(b, cfg.t_obs, cfg.latent_dim)
        else:
            raise ValueError("this model conditions on vision: obs_window needs 'latent' (or 'image')")
        return (z - self.latent_mean) / self.latent_std

    # ------------------------------------------------------------- the model
    @property
    def network_device(self) -> torch.device:
        """Where the networks run (:meth:`place_networks`); the rest of the policy stays where ``.to()`` put it."""
        return next(self.unet.parameters()).device

    def place_networks(self, device: torch.device | str) -> None:
        """Run the networks (ε_θ, the observation encoder, the visual encoder) on ``device``, and nothing else.

        The windows, the normalisation, the plans and everything a decision does with them (guidance, the
        certificate, ``F_hat``) stay on the CPU, where these small tensors are fastest; each network call
        moves its inputs to ``device`` and its output back (``runtime.device``). Traced calls are redone.
        """
        for net in (self.unet, self.obs_encoder, self.encoder):
            if net is not None:
                net.to(device)
        if self._jit is not None:
            self._jit = {}

    def _condition(self, feats: torch.Tensor) -> torch.Tensor:
        dev = self.network_device
        return self.obs_encoder(feats.to(dev)).to(feats.device)

    def encode_condition(self, obs_window: Mapping[str, Any], action_window: Any = None) -> torch.Tensor:
        """The conditioning vector C ``(B, cond_dim)`` (B = 1 for an unbatched window); compute once per plan."""
        feats, _ = self._window(obs_window, action_window)
        return self._condition(feats)

    def predict_noise(self, cond: torch.Tensor, x_k: torch.Tensor, k: int | torch.Tensor) -> torch.Tensor:
        """ε_θ(C, x^k, k) on normalised plans ``x_k (M, t_pred, 2)``.

        ``cond`` is ``(B, cond_dim)`` with ``M`` a multiple of ``B``: rows ``b*n .. b*n+n-1`` of
        ``x_k`` (``n = M / B``) are the samples of condition ``b``. A student's U-Net predicts the clean plan
        (:meth:`noise_of_output`); the samplers get its ε.
        """
        m, b = x_k.shape[0], cond.shape[0]
        if m != b:
            if m % b:
                raise ValueError(f"x_k batch {m} is not a multiple of the condition batch {b}")
            cond = cond.repeat_interleave(m // b, dim=0) if b > 1 else cond
        dev = self.network_device
        if x_k.device != dev:  # networks placed on another device: inputs there, the output back
            k_dev = k.to(dev) if isinstance(k, torch.Tensor) else k
            out = self._network_call(cond.to(dev), x_k.to(dev), k_dev).to(x_k.device)
        else:
            out = self._network_call(cond, x_k, k)
        return self.noise_of_output(out, x_k, k)

    def noise_of_output(self, out: torch.Tensor, x_k: torch.Tensor, k: int | torch.Tensor) -> torch.Tensor:
        """ε from the U-Net's output: the output itself, or, for a few-step student (``distilled_steps``), whose U-Net
        predicts the clean plan ``x^0`` (well conditioned where ``ᾱ_k`` is tiny, the first of its jumps, where ε
        would have to be exact to a thousandth), ``ε = (x^k − √ᾱ_k x^0) / √(1 − ᾱ_k)`` (Eq. 13 solved for ε)."""
        if self.config.distilled_steps is None:
            return out
        s = self.schedule
        return (x_k - coef_at(s.sqrt_alpha_bars, k, x_k) * out) / coef_at(s.sqrt_one_minus_alpha_bars, k, x_k)

    def _network_call(self, cond: torch.Tensor, x_k: torch.Tensor, k: int | torch.Tensor) -> torch.Tensor:
        if self._jit is not None and not torch.is_grad_enabled():
            return self._traced(cond, x_k, k)
        return self.unet(x_k, k, cond)

    def enable_jit(self, enabled: bool = True, *, onnx: bool = False) -> None:
        """Run inference-time ε_θ calls (under ``no_grad``) through the U-Net traced with :mod:`torch.jit`, one
        trace per input shape, kept while enabled: about 1.4× faster small-batch forwards on CPU (the Python
        overhead of the module calls goes; ``benchmarks/model_latency.py --runtimes eager,jit``). The trace shares the
        U-Net's parameters (not frozen), so it follows weight updates and loaded state dicts, and it runs the
        same kernels as eager mode: the same numbers. Training and anything that needs gradients stay eager.
        ``SharedAutonomyWrapper`` turns it on for its models (``runtime.backend`` of ``SharedAutonomyConfig``).

        With ``onnx`` the U-Net is exported to onnxruntime instead, one session for every batch size
        (:func:`~dsafe_agents.diffusion.unet_onnx.onnx_unet`, ``runtime.backend=onnx``): 1.5-2× faster than the trace
        here, numbers within about 1e-6 of eager mode, and a copy of the weights, so the cache is rebuilt at every call
        of this method. Only calls on the CPU use it: networks placed on another device run the trace there.
        """
        if onnx:
            from dsafe_agents.diffusion.unet_onnx import require_onnxruntime

            require_onnxruntime()  # a missing dependency is an error now, not at the first handover
        if not enabled:
            self._jit = None
        elif self._jit is None or onnx or self._onnx:
            self._jit = {}
        self._onnx = bool(onnx) and enabled

    def __getstate__(self) -> dict[str, Any]:
        # traces cannot be pickled (a spawned worker gets the model without them and traces again)
        state = dict(super().__getstate__())
        if state.get("_jit") is not None:
            state["_jit"] = {}
        return state

    def warm_up_jit(self, batch: int) -> None:
        """Trace the ε_θ call for ``batch`` plans now, so that the first real replan does not pay for it (the
        first call of a shape traces, 75-125 ms here, and the second still takes 12-14 ms). No-op when jit
        is off."""
        if self._jit is None:
            return
        p = next(self.unet.parameters())
        cond = torch.zeros(1, int(self.config.cond_dim), dtype=p.dtype, device=p.device)
        x = torch.zeros(int(batch), int(self.config.t_pred), ACTION_DIM, dtype=p.dtype, device=p.device)
        with torch.no_grad():
            for _ in range(2):
                self.predict_noise(cond, x, 1)

    def _traced(self, cond: torch.Tensor, x_k: torch.Tensor, k: int | torch.Tensor) -> torch.Tensor:
        m = x_k.shape[0]
        cond = cond.expand(m, -1)
        kt = k.to(torch.long) if isinstance(k, torch.Tensor) and k.ndim == 1 else \
            torch.full((m,), int(k), device=x_k.device)
        onnx = self._onnx and x_k.device.type == "cpu"
        # cond is (m, cond_dim): x_k's shape decides; one onnxruntime session takes every batch size
        key = ("onnx", x_k.dtype) if onnx else (tuple(x_k.shape), x_k.dtype, x_k.device)
        fn = self._jit.get(key)
        if fn is None:
            if onnx:
                from dsafe_agents.diffusion.unet_onnx import onnx_unet

                fn = onnx_unet(self.unet, (x_k, kt, cond), threads=torch.get_num_threads())
            else:
                with warnings.catch_warnings():  # torch.jit is deprecated in favour of torch.compile, and works
                    warnings.simplefilter("ignore")
                    fn = torch.jit.trace(self.unet, (x_k, kt, cond), check_trace=False)
            self._jit[key] = fn
        return fn(x_k, kt, cond)

    def eps_fn(self, cond: torch.Tensor):
        """``(x_k, k) -> ε`` closure over a fixed condition, for a :class:`~dsafe_agents.diffusion.Sampler`."""
        return lambda x, k: self.predict_noise(cond, x, k)

    def denoise(
        self,
        cond: torch.Tensor,
        x_start: torch.Tensor,
        k_start: int | None = None,
        generator: torch.Generator | None = None,
        guidance: Guidance | None = None,
        *,
        sampler: Sampler | None = None,
    ) -> torch.Tensor:
        """Reverse chain from ``x_start = x^{k_start}`` (normalised; default k_start = K) → normalised ``x^0``.

        ``sampler``: the chain (default the policy's own, :attr:`sampler`: the paper's K-step DDPM chain);
        the final plan is clamped to the training action range when ``config.clip_sample``.
        """
        k_start = self.schedule.K if k_start is None else k_start
        return (sampler or self.sampler).run(self.eps_fn(cond), x_start, k_start, self.schedule, generator=generator,
                                             guidance=guidance, clip=self.config.clip_sample)

    @torch.no_grad()
    def sample(
        self,
        obs_window: Mapping[str, Any],
        action_window: Any = None,
        n: int = 15,
        generator: torch.Generator | None = None,
        *,
        sampler: Sampler | None = None,
    ) -> torch.Tensor:
        """Draw ``n`` plans in real action units: ``(n, t_pred, 2)``, or ``(B, n, t_pred, 2)`` for batched windows.

        All samples (and all windows of a batch) are denoised together; the only loop is over k.
        """
        if isinstance(n, bool) or int(n) != n or n < 1:
            raise ValueError(f"n must be an integer >= 1, got {n!r}")
        feats, batched = self._window(obs_window, action_window)
        cond = self._condition(feats)
        b, t = cond.shape[0], self.config.t_pred
        dev = cond.device
        x = torch.randn((b * n, t, ACTION_DIM), generator=generator, device=dev)
        x0 = self.denoise(cond, x, None, generator, sampler=sampler)
        a = self.unnormalize_actions(x0).reshape(b, n, t, ACTION_DIM)
        return a if batched else a[0]

    def loss(self, batch: Mapping[str, Any], generator: torch.Generator | None = None) -> torch.Tensor:
        """ε-prediction loss (Sec. II-G) of a training batch: window keys plus ``future_action (B, t_pred, 2)``."""
        cond = self.encode_condition(batch)
        x0 = self.normalize_actions(batch["future_action"])
        if x0.shape[1:] != (self.config.t_pred, ACTION_DIM):
            raise ValueError(f"future_action: expected (B, {self.config.t_pred}, 2), got {tuple(x0.shape)}")
        return epsilon_loss(lambda x, k: self.noise_of_output(self.unet(x, k, cond), x, k), x0, self.schedule,
                            generator)

    # ----------------------------------------------------------- checkpoints
    def to_payload(self) -> dict[str, Any]:
        """The checkpoint dict: plain config, tensors, embedded encoder, format version."""
        return {
            "format": POLICY_FORMAT,
            "format_version": POLICY_FORMAT_VERSION,
            "kind": self.KIND,
            "config": self.config.to_dict(),
            "obs_encoder": {k: v.detach().cpu().clone() for k, v in self.obs_encoder.state_dict().items()},
            "unet": {k: v.detach().cpu().clone() for k, v in self.unet.state_dict().items()},
            "stats": self.stats.to_dict(),
            "encoder": None if self.encoder is None else self.encoder.to_payload(),
            "train_info": dict(self.train_info),
        }

    def save(self, path: str | os.PathLike) -> Path:
        """Write the checkpoint atomically (temp file + rename)."""
        return save_checkpoint(self.to_payload(), path)

    @classmethod
    def load(cls, path: str | os.PathLike) -> DiffusionPolicy:
        """Load with ``torch.load(weights_only=True)``; ValueError naming the file for a wrong/corrupt file."""
        payload = load_checkpoint(path, POLICY_FORMAT, POLICY_FORMAT_VERSION)
        kind = payload.get("kind")
        target = cls if cls.KIND != DiffusionPolicy.KIND else DiffusionPolicy._REGISTRY.get(kind)
        if target is None or kind != target.KIND:
            raise ValueError(f"{path}: is a {kind!r} checkpoint, expected {cls.KIND!r}")
        try:
            config = target.CONFIG_CLS.from_dict(payload["config"])
            enc = payload.get("encoder")
            encoder = None if enc is None else VisualAutoencoder.from_payload(enc, f"{path} (embedded encoder)")
            model = target(config, Normalizer.from_dict(payload["stats"]), encoder)
            model.obs_encoder.load_state_dict(payload["obs_encoder"])
            model.unet.load_state_dict(payload["unet"])
        except (KeyError, TypeError, RuntimeError) as e:
            raise ValueError(f"{path}: damaged {kind} checkpoint: {e}") from e
        model.train_info = dict(payload.get("train_info", {}))
        return model.eval()


    @classmethod
    def load_default(cls) -> DiffusionPolicy:
        """The checkpoint shipped with the package (``dsafe_agents/defaults/<kind>.pt``, see ``dsafe ship``)."""
        from dsafe_agents.shipped import DEFAULTS_DIR, verify_shipped

        if cls.KIND == DiffusionPolicy.KIND:
            raise ValueError("load_default needs a concrete kind: Evaluator.load_default() or Copilot.load_default()")
        return cls.load(verify_shipped(DEFAULTS_DIR / f"{cls.KIND}.pt"))
