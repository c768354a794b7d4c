"""The differentiable kinematic surrogate ``F_hat`` (paper Sec. II-D, II-F).

A kinematic bicycle (the equation lives in :mod:`dsafe_env.kinematics`, shared
with the map-track environment) whose parameters are identified from recorded
rollouts by gradient descent on the multi-step position error. The surrogate
is used for every inference-time rollout: the horizon certificate of the risk
trigger (Eq. 3-4) and the safety guidance of the copilot (Eq. 5, Alg. 1).

Inputs are env states ``[x, y, theta, vx, vy]`` and action plans
``[a_s, a_v]``; outputs are the poses ``[x, y, theta]`` after each action.
The front-wheel angle at the start of a plan is taken as the steady state of
the previous action when it is known (``prev_action``), else straight.
"""

from __future__ import annotations

import json
import math
import os
import tempfile
from collections.abc import Callable
from dataclasses import dataclass, fields
from pathlib import Path
from types import SimpleNamespace

import numpy as np
import torch

from dsafe_agents.shipped import verify_shipped
from dsafe_env.kinematics import BicycleParams, bicycle_rollout, bicycle_rollout_vjp, model_state, steering_target

FORMAT_VERSION = 1
DEFAULT_PATH = Path(__file__).parent / "defaults" / "bicycle.json"
# Positive parameters are fitted in log space, the steering lag in logit space;
# the wheelbase and the wheels' steering limit are CarRacing's geometry and stay fixed (only steer_max / wheelbase
# is identifiable from trajectories).
_LOG_PARAMS = ("steer_max", "accel", "brake", "drag", "understeer", "accel_falloff")
_SMALL_PARAM_FLOOR = 1e-6


class BicycleModel(torch.nn.Module):
    """Kinematic bicycle surrogate with learnable parameters (``F_hat`` of Sec. II-F)."""

    def __init__(self, params: BicycleParams | None = None) -> None:
        super().__init__()
        p = params or BicycleParams()
        self.wheelbase = float(p.wheelbase)
        self.steer_limit = float(p.steer_limit)
        self.dt = float(p.dt)
        for name in _LOG_PARAMS:
            v = max(getattr(p, name), _SMALL_PARAM_FLOOR if name in ("understeer", "accel_falloff") else 1e-9)
            self.register_parameter(f"log_{name}", torch.nn.Parameter(torch.tensor(math.log(v), dtype=torch.float64)))
        lag = min(max(p.steer_lag, 1e-4), 1 - 1e-4)
        self.logit_steer_lag = torch.nn.Parameter(torch.tensor(math.log(lag / (1 - lag)), dtype=torch.float64))
        self._frozen: tuple[tuple[int, ...], SimpleNamespace] | None = None  # (parameter versions, float params)

    # --------------------------------------------------------------- params
    def _params(self, dtype: torch.dtype) -> SimpleNamespace:
        """The parameters in model units: tensors while they are being fitted, plain floats when frozen.

        Floats keep a differentiated rollout (guidance, at every reverse step) from recording the
        parameters' share of the graph when nothing asks for their gradient.
        """
        ns = SimpleNamespace(wheelbase=self.wheelbase, steer_limit=self.steer_limit, dt=self.dt)
        fitting = torch.is_grad_enabled() and self.logit_steer_lag.requires_grad
        for name in _LOG_PARAMS:
            value = getattr(self, f"log_{name}").exp()
            setattr(ns, name, value.to(dtype) if fitting else float(value))
        lag = torch.sigmoid(self.logit_steer_lag)
        ns.steer_lag = lag.to(dtype) if fitting else float(lag)
        return ns

    def to_params(self) -> BicycleParams:
        """The current parameters as plain floats."""
        with torch.no_grad():
            ns = self._params(torch.float64)
            values = {f.name: float(getattr(ns, f.name)) for f in fields(BicycleParams)}
        return BicycleParams(**values)

    # -------------------------------------------------------------- rollout
    def _frozen_params(self) -> SimpleNamespace:
        """:meth:`_params` as plain floats, recomputed only when a parameter has changed (its version counter)."""
        versions = tuple(p._version for p in self.parameters())
        if self._frozen is None or self._frozen[0] != versions:
            with torch.no_grad():
                self._frozen = (versions, self._params(torch.float64))
        return self._frozen[1]

    @staticmethod
    def _check_inputs(state: torch.Tensor | np.ndarray, actions: torch.Tensor | np.ndarray) -> None:
        if state.shape[-1] != 5:
            raise ValueError(f"state must have shape (..., 5) = [x, y, theta, vx, vy], got {tuple(state.shape)}")
        if actions.ndim < 2 or actions.shape[-1] != 2:
            raise ValueError(f"actions must have shape (..., T, 2), got {tuple(actions.shape)}")
        if not bool(torch.isfinite(torch.as_tensor(state)).all()):
            raise ValueError("state contains NaN or infinite values")

    def _prepared(self, state: torch.Tensor, actions: torch.Tensor, prev_action: torch.Tensor | None):
        """``(q0, clipped actions, params)`` of a rollout, broadcast to one batch shape (:meth:`rollout`)."""
        state = torch.as_tensor(state)
        actions = torch.as_tensor(actions)
        dtype = actions.dtype if actions.is_floating_point() else torch.float32
        actions = actions.to(dtype).clamp(-1.0, 1.0)
        self._check_inputs(state, actions)
        p = self._params(dtype)
        delta0 = 0.0 if prev_action is None else steering_target(torch.as_tensor(prev_action, dtype=dtype)[..., 0], p)
        q0 = model_state(state.to(dtype), delta0)
        batch = torch.broadcast_shapes(q0.shape[:-1], actions.shape[:-2])
        return q0.expand(*batch, 5), actions.expand(*batch, *actions.shape[-2:]), p

    def _prepared_numpy(self, state: torch.Tensor, actions: torch.Tensor, prev_action: torch.Tensor | None):
        """:meth:`_prepared` in float64 numpy with the frozen parameters."""
        state, actions, prev_action = (t.detach().cpu() if isinstance(t, torch.Tensor) else t
                                       for t in (state, actions, prev_action))
        state = np.asarray(state, dtype=np.float64)
        actions = np.clip(np.asarray(actions, dtype=np.float64), -1.0, 1.0)
        self._check_inputs(state, actions)
        p = self._frozen_params()
        delta0 = 0.0 if prev_action is None else steering_target(np.asarray(prev_action, dtype=np.float64)[..., 0], p)
        q0 = model_state(state, delta0)
        batch = np.broadcast_shapes(q0.shape[:-1], actions.shape[:-2])
        return np.broadcast_to(q0, (*batch, 5)), np.broadcast_to(actions, (*batch, *actions.shape[-2:])), p

    def rollout(
        self, state: torch.Tensor, actions: torch.Tensor, prev_action: torch.Tensor | None = None
    ) -> torch.Tensor:
        """Poses ``(..., T, 3)`` = ``[x, y, theta]`` after each of ``actions`` ``(..., T, 2)``.

        ``state`` is ``(..., 5)`` env states (broadcast against the plans'
        batch dims), ``prev_action`` ``(..., 2)`` the action applied before
        the plan starts. Actions are clipped to [-1, 1] as the env clips them
        (so guidance gains nothing by pushing past the limits). Differentiable
        with respect to ``actions`` and the parameters; when no gradient is asked for (``torch.no_grad``, or
        nothing that requires one), the same rollout runs in numpy, several times faster on small batches.
        """
        if not self._records_graph(state, actions, prev_action):  # the same rollout, faster in numpy
            floating = isinstance(actions, torch.Tensor) and actions.is_floating_point()
            dtype = actions.dtype if floating else torch.float32
            q0, clipped, p = self._prepared_numpy(state, actions, prev_action)
            return torch.from_numpy(bicycle_rollout(q0, clipped, p)[..., :3]).to(dtype)
        q0, actions, p = self._prepared(state, actions, prev_action)
        return bicycle_rollout(q0, actions, p)[..., :3]

    def _records_graph(self, *inputs: object) -> bool:
        """Whether a rollout of ``inputs`` must record an autograd graph: grad mode is on and an input or a
        parameter asks for a gradient."""
        if not torch.is_grad_enabled():
            return False
        tensors = [t for t in inputs if isinstance(t, torch.Tensor)] + list(self.parameters())
        return any(t.requires_grad for t in tensors)

    def plan_rollout(self, state: torch.Tensor | np.ndarray, prev_action: torch.Tensor | np.ndarray | None = None
                     ) -> PlanRollout:
        """``F_hat`` from ``state`` ``(..., 5)`` (and ``prev_action``), for many plans: a :class:`PlanRollout`.

        The start of the rollout (the model state, the initial wheel angle) and the frozen parameters are
        computed once here; each call of the result rolls out plans and gives their vector-Jacobian product,
        in float64 numpy, with no autograd graph. This is the guidance's call at every reverse step.
        """
        state, prev_action = _as_float64(state), _as_float64(prev_action)
        if state.shape[-1:] != (5,) or not np.isfinite(state).all():
            raise ValueError(f"state must be finite with shape (..., 5) = [x, y, theta, vx, vy], got {state.tolist()}")
        p = self._frozen_params()
        delta0 = 0.0 if prev_action is None else steering_target(prev_action[..., 0], p)
        return PlanRollout(model_state(state, delta0), p)

    def forward(self, state: torch.Tensor, actions: torch.Tensor, prev_action: torch.Tensor | None = None):
        return self.rollout(state, actions, prev_action)

    # ------------------------------------------------------------------- io
    def save(self, path: str | Path, report: dict | None = None) -> None:
        """Write the parameters (and an optional fit report) as JSON, atomically."""
        path = Path(path)
        path.parent.mkdir(parents=True, exist_ok=True)
        doc = {"format_version": FORMAT_VERSION, "kind": "bicycle", "params": self.to_params().as_dict()}
        if report is not None:
            doc["report"] = report
        fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=path.name, suffix=".tmp")
        with os.fdopen(fd, "w") as f:
            json.dump(doc, f, indent=2)
        os.chmod(tmp, 0o644)  # mkstemp creates 0600; a model file is meant to be shared
        os.replace(tmp, path)

    @classmethod
    def load(cls, path: str | Path) -> BicycleModel:
        """Read a model written by :meth:`save`, frozen (no parameter gradients); clear errors for other files."""
        path = Path(path)
        try:
            doc = json.loads(path.read_text())
        except (OSError, json.JSONDecodeError) as e:
            raise ValueError(f"{path}: not a readable bicycle-model JSON file ({e})") from e
        kind = doc.get("kind") if isinstance(doc, dict) else None
        if kind != "bicycle":
            raise ValueError(f"{path}: not a bicycle-model file (kind={kind!r})")
        if doc.get("format_version") != FORMAT_VERSION:
            raise ValueError(f"{path}: format version {doc.get('format_version')!r}, expected {FORMAT_VERSION}")
        try:
            params = BicycleParams(**doc["params"])
        except TypeError as e:
            raise ValueError(f"{path}: bad parameters ({e})") from e
        return cls(params).requires_grad_(False)  # a loaded model is used, not fitted (``requires_grad_(True)``)

    @classmethod
    def default(cls) -> BicycleModel:
        """The shipped fitted model (checked against the manifest's sha256), or CarRacing-like defaults if none is
        shipped."""
        if not DEFAULT_PATH.exists():
            return cls()
        return cls.load(verify_shipped(DEFAULT_PATH))


def _as_float64(t: torch.Tensor | np.ndarray | None) -> np.ndarray | None:
    """A tensor or array as a float64 numpy array (None stays None)."""
    if isinstance(t, torch.Tensor):
        t = t.detach().cpu().numpy()
    return None if t is None else np.asarray(t, dtype=np.float64)


def _sum_to(g: np.ndarray, shape: tuple[int, ...]) -> np.ndarray:
    """``g`` summed over the dims a broadcast to its shape added or stretched from ``shape`` (autograd's reduction)."""
    lead = g.ndim - len(shape)
    g = g.sum(axis=tuple(range(lead))) if lead else g
    stretched = tuple(i for i, n in enumerate(shape) if n == 1 and g.shape[i] != 1)
    return g.sum(axis=stretched, keepdims=True) if stretched else g


class PlanRollout:
    """``F_hat`` from one fixed start (:meth:`BicycleModel.plan_rollout`): rollouts of plans and their adjoint.

    ``rollout(actions)`` takes plans ``(..., T, 2)`` in real action units (float64 numpy, broadcast against the
    start's batch dims) and returns ``(poses, vjp)``: the poses ``[x, y, theta]`` after each action ``(..., T, 3)``
    and ``vjp(grad_poses)``, which maps the gradient of a scalar with respect to the first ``m <= 3`` pose channels
    ``(..., T, m)`` to its gradient with respect to ``actions`` (summed over broadcast dims to ``actions``' shape):
    the one autograd gives through :meth:`BicycleModel.rollout`, the clip to [-1, 1] included (slope 0 beyond).
    """

    def __init__(self, q0: np.ndarray, params: SimpleNamespace) -> None:
        self.q0, self.params = q0, params

    def __call__(self, actions: np.ndarray) -> tuple[np.ndarray, Callable[[np.ndarray], np.ndarray]]:
        actions = np.asarray(actions, dtype=np.float64)
        if actions.ndim < 2 or actions.shape[-1] != 2:
            raise ValueError(f"actions must have shape (..., T, 2), got {actions.shape}")
        clipped = np.clip(actions, -1.0, 1.0)
        batch = np.broadcast_shapes(self.q0.shape[:-1], actions.shape[:-2])
        q0 = np.broadcast_to(self.q0, (*batch, 5))
        clipped = np.broadcast_to(clipped, (*batch, *actions.shape[-2:]))
        states = bicycle_rollout(q0, clipped, self.params)

        def vjp(grad_poses: np.ndarray) -> np.ndarray:
            if grad_poses.shape[-1] > 3:
                raise ValueError(f"grad_poses must have at most the 3 pose channels [x, y, theta], got "
                                 f"{grad_poses.shape}")
            g = bicycle_rollout_vjp(q0, clipped, self.params, grad_poses, states=states)
            return _sum_to(np.where(np.abs(actions) <= 1.0, g, 0.0), actions.shape)

        return states[..., :3], vjp


# -------------------------------------------------------------------- fitting
@dataclass
class FitConfig:
    """Identification of the surrogate's parameters from recorded rollouts.

    Attributes:
        horizon: rollout length of the fitting loss (steps; 15 = the copilot's plan).
        iterations: Adam steps.
        batch_size: windows per step.
        lr: Adam learning rate (on log / logit parameters).
        heading_weight: weight of the squared heading error (rad^2) against position error (units^2).
        seed: window sampling seed.
    """

    horizon: int = 15
    iterations: int = 400
    batch_size: int = 256
    lr: float = 0.05
    heading_weight: float = 10.0
    seed: int = 0

    def __post_init__(self) -> None:
        for name in ("horizon", "iterations", "batch_size"):
            if int(getattr(self, name)) < 1:
                raise ValueError(f"FitConfig.{name} must be >= 1, got {getattr(self, name)!r}")
        if not self.lr > 0:
            raise ValueError(f"FitConfig.lr must be > 0, got {self.lr!r}")


def window_starts(episode_ends: np.ndarray, horizon: int) -> np.ndarray:
    """Global indices ``t`` with ``t - 1`` and ``t + horizon`` inside the same episode."""
    starts, begin = [], 0
    for end in np.asarray(episode_ends, dtype=np.int64):
        if end - begin > horizon + 1:
            starts.append(np.arange(begin + 1, end - horizon))
        begin = int(end)
    if not starts:
        raise ValueError(f"no episode is longer than horizon + 2 = {horizon + 2} steps")
    return np.concatenate(starts)


def _windows(states: torch.Tensor, actions: torch.Tensor, t: torch.Tensor, horizon: int):
    idx = t[:, None] + torch.arange(horizon)[None, :]
    return states[t], actions[idx], actions[t - 1], states[idx + 1]


def pose_errors(model: BicycleModel, states: np.ndarray, actions: np.ndarray, starts: np.ndarray, horizon: int):
    """Position error ``(n, horizon)`` and absolute heading error of the surrogate on recorded windows."""
    s = torch.as_tensor(states, dtype=torch.float64)
    a = torch.as_tensor(actions, dtype=torch.float64)
    t = torch.as_tensor(starts)
    with torch.no_grad():
        s0, plan, prev, target = _windows(s, a, t, horizon)
        pred = model.rollout(s0, plan, prev)
    pos = torch.linalg.norm(pred[..., :2] - target[..., :2], dim=-1)
    head = torch.remainder(pred[..., 2] - target[..., 2] + math.pi, 2 * math.pi) - math.pi
    return pos.numpy(), head.abs().numpy()


def fit_bicycle(
    states: np.ndarray,
    actions: np.ndarray,
    episode_ends: np.ndarray,
    config: FitConfig | None = None,
    init: BicycleParams | None = None,
    progress: bool = False,
) -> BicycleModel:
    """Identify the bicycle parameters from recorded ``states`` ``(T, 5)`` and ``actions`` ``(T, 2)``.

    Minimises the mean squared position error (plus weighted heading error)
    of ``config.horizon``-step rollouts started at random recorded states.
    """
    cfg = config or FitConfig()
    states = np.asarray(states, dtype=np.float64)
    actions = np.asarray(actions, dtype=np.float64)
    if states.ndim != 2 or states.shape[1] != 5 or actions.shape != (len(states), 2):
        raise ValueError(f"expected states (T, 5) and actions (T, 2), got {states.shape} and {actions.shape}")
    starts = window_starts(episode_ends, cfg.horizon)
    model = BicycleModel(init)
    opt = torch.optim.Adam(model.parameters(), lr=cfg.lr)
    gen = torch.Generator().manual_seed(cfg.seed)
    s = torch.as_tensor(states)
    a = torch.as_tensor(actions)
    st = torch.as_tensor(starts)
    iterator = range(cfg.iterations)
    if progress:
        from tqdm import tqdm

        iterator = tqdm(iterator, desc="fit dynamics", unit="it")
    for _ in iterator:
        t = st[torch.randint(len(st), (min(cfg.batch_size, len(st)),), generator=gen)]
        s0, plan, prev, target = _windows(s, a, t, cfg.horizon)
        pred = model.rollout(s0, plan, prev)
        pos = ((pred[..., :2] - target[..., :2]) ** 2).sum(-1)
        head = (torch.remainder(pred[..., 2] - target[..., 2] + math.pi, 2 * math.pi) - math.pi) ** 2
        loss = (pos + cfg.heading_weight * head).mean()
        opt.zero_grad()
        loss.backward()
        opt.step()
        if progress:
            iterator.set_postfix(loss=f"{loss.item():.3f}")
    return model
