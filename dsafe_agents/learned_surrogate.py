"""A learned surrogate of the car for the recoverability check (beyond the paper).

The kinematic bicycle ``F_hat`` (:mod:`dsafe_agents.surrogate`) moves the car along its heading. CarRacing's car
slides: its velocity leaves its heading in a bend, under hard braking and on the grass, and near the edge ``F_hat``
is optimistic by more than a unit in a tenth of the recovery manoeuvres at 10-30 units/s
(:func:`compare_on_manoeuvres`, printed by ``dsafe fit-recovery-surrogate``). The check needs a margin for that
error, and that margin is what takes over drivers who pass the edge closely. This model
learns one step of the car's motion in its own frame from drives with recovery manoeuvres mixed in
(:mod:`dsafe_agents.data.manoeuvres`), and the check rolls its manoeuvres through it when
``trigger.recovery.surrogate`` names it. ``F_hat`` stays the model of the copilot's guidance, whose gradient it
gives in closed form.

One step ``t -> t + 1`` (``dt`` = 0.1 s): from the body-frame velocity ``(u, w)`` (forward, left; units/s), the
yaw rate ``omega`` (rad/s, the heading's change over the last step), the action and the previous action,
and the certificate ``V`` at the car's position (clipped to ``±V_CLIP``: on the grass the tyres grip less),
a two-layer perceptron predicts the changes of ``u``, ``w`` and ``omega`` and the displacement in the body
frame; the heading then turns by ``(omega + d_omega) dt``. Everything is in the car's frame, so the model
does not depend on where the track is or which way it runs.
"""

from __future__ import annotations

import functools
import math
import os
import tempfile
import time
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch

from dsafe_agents.shipped import DEFAULTS_DIR, verify_shipped
from dsafe_env.kinematics import CONTROL_PERIOD

FORMAT_VERSION = 1
KIND = "recovery_surrogate"
FEATURES = 8
# feature scales: forward and lateral speed (units/s), yaw rate (rad/s), certificate value (units, clipped)
SPEED_SCALE, LATERAL_SCALE, YAW_SCALE, V_CLIP = 30.0, 10.0, 3.0, 3.0
# output scales: change of u and w (units/s), of omega (rad/s), body-frame displacement forward and left (units)
OUTPUT_SCALE = (5.0, 5.0, 3.0, 3.0, 1.0)
MAX_OFF_ROAD = 3.0  # world units: steps that start deeper off the road than this are not fitted
NEAR_EDGE = (-1.0, 3.0)  # world units: a lowest V outside this band is as far off or as safe as any margin asks


def body_velocity(states: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Forward and leftward speed ``(u, w)`` (units/s) of env states ``[x, y, theta, vx, vy]`` ``(..., 5)``."""
    c, s = np.cos(states[..., 2]), np.sin(states[..., 2])
    return c * states[..., 3] + s * states[..., 4], -s * states[..., 3] + c * states[..., 4]


def wrap_angle(a: Any) -> Any:
    """An angle (rad) in ``[-pi, pi)``."""
    return (a + math.pi) % (2 * math.pi) - math.pi


def yaw_rate(prev_state: Any, state: Any) -> float:
    """The heading's change over the last step (rad/s) from two env states; 0 without a previous state."""
    if prev_state is None:
        return 0.0
    return float(wrap_angle(float(state[2]) - float(prev_state[2])) / CONTROL_PERIOD)


def step_features(u: Any, w: Any, omega: Any, action: Any, prev_action: Any, v: Any) -> np.ndarray:
    """The network's input ``(..., FEATURES)`` (module docstring), scaled to about unit size."""
    return np.stack([u / SPEED_SCALE, w / LATERAL_SCALE, omega / YAW_SCALE, action[..., 0], action[..., 1],
                     prev_action[..., 0], prev_action[..., 1], np.clip(v, -V_CLIP, V_CLIP) / V_CLIP], axis=-1)


class LearnedSurrogate(torch.nn.Module):
    """One step of the car's motion in its own frame (module docstring); :meth:`rollout` rolls plans through it."""

    def __init__(self, hidden: int = 128) -> None:
        super().__init__()
        if isinstance(hidden, bool) or not isinstance(hidden, int) or not 1 <= hidden <= 4096:
            raise ValueError(f"hidden must be an integer in 1..4096, got {hidden!r}")
        self.hidden = hidden
        self.net = torch.nn.Sequential(torch.nn.Linear(FEATURES, hidden), torch.nn.SiLU(),
                                       torch.nn.Linear(hidden, hidden), torch.nn.SiLU(),
                                       torch.nn.Linear(hidden, len(OUTPUT_SCALE)))

    def forward(self, features: torch.Tensor) -> torch.Tensor:
        """The step's outputs ``(..., 5)`` divided by ``OUTPUT_SCALE`` (the changes of ``u``, ``w``, ``omega``, the
        body-frame displacement)."""
        return self.net(features)

    def _step(self, features: np.ndarray) -> np.ndarray:
        """One step's outputs in model units (``OUTPUT_SCALE``) for float64 features ``(N, FEATURES)``; torch on the
        threads that ``runtime.threads`` gives it (numpy's BLAS would start threads of its own in every worker)."""
        with torch.no_grad():
            out = self.net(torch.from_numpy(features.astype(np.float32)))
        return out.double().numpy() * np.asarray(OUTPUT_SCALE)

    def rollout(self, state: Any, actions: Any, prev_action: Any = None, *, certificate: Any,
                yaw_rate: Any = 0.0) -> np.ndarray:
        """Poses ``(..., T, 3)`` = ``[x, y, theta]`` after each of ``actions`` ``(..., T, 2)`` from env states ``state``
        ``(..., 5)`` (broadcast against the plans' batch dims); ``prev_action`` ``(..., 2)`` the action before the
        plan (None: zeros), ``yaw_rate`` (rad/s, a float or per state) the heading's change over the last step, and
        ``certificate`` the map's ``V``. Actions are clipped to [-1, 1] as the env clips them. Float64 numpy."""
        actions = np.clip(np.asarray(actions, dtype=np.float64), -1.0, 1.0)
        state = np.asarray(state, dtype=np.float64)
        if state.shape[-1:] != (5,) or actions.ndim < 2 or actions.shape[-1] != 2:
            raise ValueError(f"expected states (..., 5) and actions (..., T, 2), got {state.shape} and {actions.shape}")
        batch = np.broadcast_shapes(state.shape[:-1], actions.shape[:-2])
        n, t_len = int(np.prod(batch)), actions.shape[-2]
        plans = np.broadcast_to(actions, (*batch, t_len, 2)).reshape(n, t_len, 2)
        q = np.broadcast_to(state, (*batch, 5)).reshape(n, 5)
        prev = np.zeros((n, 2)) if prev_action is None else np.broadcast_to(
            np.asarray(prev_action, dtype=np.float64), (*batch, 2)).reshape(n, 2)
        omega = np.broadcast_to(np.asarray(yaw_rate, dtype=np.float64), batch).reshape(n).copy()
        x, y, theta = q[:, 0].copy(), q[:, 1].copy(), q[:, 2].copy()
        u, w = body_velocity(q)
        out = np.empty((n, t_len, 3))
        for k in range(t_len):
            v = np.asarray(certificate.value(np.stack([x, y], axis=-1)), dtype=np.float64)
            d = self._step(step_features(u, w, omega, plans[:, k], prev, v))
            c, s = np.cos(theta), np.sin(theta)
            x, y = x + c * d[:, 3] - s * d[:, 4], y + s * d[:, 3] + c * d[:, 4]
            theta = theta + (omega + d[:, 2]) * CONTROL_PERIOD
            u, w, omega, prev = u + d[:, 0], w + d[:, 1], omega + d[:, 2], plans[:, k]
            out[:, k, 0], out[:, k, 1], out[:, k, 2] = x, y, theta
        return out.reshape(*batch, t_len, 3)

    def bind(self, certificate: Any, yaw_rate: Any) -> BoundSurrogate:
        """This model on one map from a yaw rate (rad/s; a float, or an array that broadcasts against the plans'
        batch dims), with ``F_hat``'s ``rollout(state, actions, prev_action)``."""
        return BoundSurrogate(self, certificate, yaw_rate)

    # ------------------------------------------------------------------- io
    def save(self, path: str | Path, report: dict[str, Any] | None = None) -> None:
        """Write the weights and a report (``torch.save``, atomically); :meth:`load` reads them back."""
        path = Path(path)
        path.parent.mkdir(parents=True, exist_ok=True)
        doc = {"kind": KIND, "format_version": FORMAT_VERSION, "hidden": self.hidden,
               "state_dict": {k: v.detach().cpu() for k, v in self.state_dict().items()}, "report": report or {}}
        fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=".tmp")
        os.close(fd)
        try:
            torch.save(doc, tmp)
            os.chmod(tmp, 0o644)
            os.replace(tmp, path)
        finally:
            if os.path.exists(tmp):
                os.unlink(tmp)

    @classmethod
    def load(cls, path: str | Path) -> LearnedSurrogate:
        """Read a model written by :meth:`save` (``weights_only=True``), frozen; clear errors for other files."""
        path = Path(path)
        try:
            doc = torch.load(path, map_location="cpu", weights_only=True)
        except (OSError, RuntimeError, ValueError) as e:
            raise ValueError(f"{path}: not a readable learned-surrogate file ({e})") from e
        kind = doc.get("kind") if isinstance(doc, dict) else None
        if kind != KIND:
            raise ValueError(f"{path}: not a learned-surrogate file (kind={kind!r}, expected {KIND!r})")
        if doc.get("format_version") != FORMAT_VERSION:
            raise ValueError(f"{path}: format version {doc.get('format_version')!r}, expected {FORMAT_VERSION}")
        model = cls(int(doc["hidden"]))
        try:
            model.load_state_dict(doc["state_dict"])
        except (RuntimeError, KeyError) as e:
            raise ValueError(f"{path}: weights do not fit a {KIND} of {doc['hidden']} hidden units ({e})") from e
        return model.requires_grad_(False).eval()

    @classmethod
    def named(cls, name: str) -> LearnedSurrogate:
        """A shipped model by file name (checked against the manifest) or a model file by path; found, checked and
        loaded once per name, so that a check at every replan pays only a lookup."""
        return _named(name)


@functools.cache
def _named(name: str) -> LearnedSurrogate:
    shipped = DEFAULTS_DIR / name
    if os.sep not in name and shipped.exists():
        return _load_cached(str(verify_shipped(shipped).resolve()))
    if not Path(name).is_file():
        raise FileNotFoundError(f"learned surrogate {name!r}: neither a file in {DEFAULTS_DIR} nor a path")
    return _load_cached(str(Path(name).resolve()))


@functools.cache
def _load_cached(path: str) -> LearnedSurrogate:
    return LearnedSurrogate.load(path)


class BoundSurrogate:
    """A :class:`LearnedSurrogate` on one map from one yaw rate: ``rollout(state, actions, prev_action)`` gives torch
    poses as ``F_hat``'s does, so that :func:`~dsafe_agents.recovery.steps_to_unrecoverable` takes either."""

    def __init__(self, model: LearnedSurrogate, certificate: Any, yaw_rate: Any) -> None:
        self.model, self.certificate, self.yaw_rate = model, certificate, np.asarray(yaw_rate, dtype=np.float64)

    def rollout(self, state: Any, actions: Any, prev_action: Any = None) -> torch.Tensor:
        as_np = lambda t: None if t is None else (t.detach().cpu().numpy() if isinstance(t, torch.Tensor) else t)  # noqa: E731
        poses = self.model.rollout(as_np(state), as_np(actions), as_np(prev_action), certificate=self.certificate,
                                   yaw_rate=self.yaw_rate)
        return torch.from_numpy(poses).float()


# ---------------------------------------------------------------------- fitting
@dataclass(frozen=True)
class LearnedSurrogateFit:
    """Fitting of the learned surrogate on one-step transitions.

    Attributes:
        hidden: units of each hidden layer.
        iterations: Adam steps.
        batch_size: transitions per step.
        lr: Adam learning rate.
        val_fraction: share of the drives held out (the report's errors are theirs).
        seed: seed of the split and of the batches.
    """

    hidden: int = 128
    iterations: int = 4000
    batch_size: int = 1024
    lr: float = 2e-3
    val_fraction: float = 0.2
    seed: int = 0

    def __post_init__(self) -> None:
        for name in ("iterations", "batch_size"):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, int) or v < 1:
                raise ValueError(f"{name} must be an integer >= 1, got {v!r}")
        if not self.lr > 0:
            raise ValueError(f"lr must be > 0, got {self.lr!r}")
        if not 0 <= self.val_fraction < 1:
            raise ValueError(f"val_fraction must be in [0, 1), got {self.val_fraction!r}")


def transitions(drives: Any) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """One-step pairs of recorded drives (:class:`~dsafe_agents.data.manoeuvres.ManoeuvreDrives`): features
    ``(N, FEATURES)``, scaled targets ``(N, 5)`` and the drive index of each pair, over the steps whose next step
    is in the same drive and that start at most ``MAX_OFF_ROAD`` units off the road."""
    s, a, sdf, ends = drives.states, drives.actions.astype(np.float64), drives.sdf, drives.episode_ends
    n = len(s)
    drive = np.searchsorted(ends, np.arange(n), side="right")
    first = np.zeros(n, bool)
    first[np.r_[0, ends[:-1]].astype(int)] = True
    v_here = np.where(first, V_CLIP, np.r_[V_CLIP, sdf[:-1]])  # V at the state: after the previous step
    u, w = body_velocity(s)
    omega = np.where(first, 0.0, wrap_angle(s[:, 2] - np.r_[s[:1, 2], s[:-1, 2]]) / CONTROL_PERIOD)
    prev = np.where(first[:, None], 0.0, np.r_[np.zeros((1, 2)), a[:-1]])
    keep = np.ones(n, bool)
    keep[np.asarray(ends, int) - 1] = False
    keep &= v_here > -MAX_OFF_ROAD
    t = np.flatnonzero(keep)
    nxt = t + 1
    dth = wrap_angle(s[nxt, 2] - s[t, 2])
    c, sn = np.cos(s[t, 2]), np.sin(s[t, 2])
    dx, dy = s[nxt, 0] - s[t, 0], s[nxt, 1] - s[t, 1]
    targets = np.stack([u[nxt] - u[t], w[nxt] - w[t], dth / CONTROL_PERIOD - omega[t], c * dx + sn * dy,
                        -sn * dx + c * dy], axis=-1) / np.asarray(OUTPUT_SCALE)
    return step_features(u[t], w[t], omega[t], a[t], prev[t], v_here[t]), targets, drive[t]


def fit_learned_surrogate(drives: Any, config: LearnedSurrogateFit | None = None, *, progress: bool = False,
                          ) -> tuple[LearnedSurrogate, dict[str, Any]]:
    """Fit a :class:`LearnedSurrogate` on the one-step :func:`transitions` of ``drives`` (mean squared scaled
    error), holding out ``val_fraction`` of the drives; the model and a report (losses, sizes, wall time)."""
    cfg = config or LearnedSurrogateFit()
    x, y, drive = transitions(drives)
    n_drives = len(drives.episode_ends)
    rng = np.random.default_rng(cfg.seed)
    held = rng.permutation(n_drives)[: int(round(cfg.val_fraction * n_drives))]
    val = np.isin(drive, held)
    if not (~val).any():
        raise ValueError(f"no transitions left to fit: {len(x)} in all, {int(val.sum())} held out")
    torch.manual_seed(cfg.seed)
    model = LearnedSurrogate(cfg.hidden)
    xt, yt = torch.as_tensor(x[~val], dtype=torch.float32), torch.as_tensor(y[~val], dtype=torch.float32)
    opt = torch.optim.Adam(model.parameters(), lr=cfg.lr)
    gen = torch.Generator().manual_seed(cfg.seed)
    loop = range(cfg.iterations)
    if progress:
        from tqdm import tqdm

        loop = tqdm(loop, desc="fit learned surrogate", unit="it")
    start = time.perf_counter()
    for _ in loop:
        idx = torch.randint(len(xt), (min(cfg.batch_size, len(xt)),), generator=gen)
        loss = ((model(xt[idx]) - yt[idx]) ** 2).mean()
        opt.zero_grad()
        loss.backward()
        opt.step()
    with torch.no_grad():
        train_loss = float(((model(xt) - yt) ** 2).mean())
        val_loss = (float(((model(torch.as_tensor(x[val], dtype=torch.float32)) -
                            torch.as_tensor(y[val], dtype=torch.float32)) ** 2).mean()) if val.any() else None)
    report = {"fit": asdict(cfg), "transitions": int(len(x)), "held_out_drives": sorted(int(i) for i in held),
              "train_loss": train_loss, "val_loss": val_loss, "fit_seconds": round(time.perf_counter() - start, 2)}
    return model.requires_grad_(False).eval(), report


def fit_recovery_surrogate_job(out: str | Path, *, drivers: Any, seeds: Any, steps: int, family: np.ndarray,
                               fit: LearnedSurrogateFit, progress: bool = False,
                               ) -> tuple[LearnedSurrogate, dict[str, Any], Any]:
    """Drive ``drivers`` on ``seeds`` with the recovery manoeuvres ``family`` ``(B, H, 2)`` mixed in
    (:mod:`dsafe_agents.data.manoeuvres`), fit a model on them and save it to ``out``: the model, its report
    and the drives (``dsafe fit-recovery-surrogate``, the pipeline's stage)."""
    from dsafe_agents.data.manoeuvres import collect_manoeuvre_drives

    seeds = [int(s) for s in seeds]
    drives = collect_manoeuvre_drives(drivers, seeds, steps=steps, family=family, seed=fit.seed, progress=progress)
    model, report = fit_learned_surrogate(drives, fit, progress=progress)
    report |= {"drivers": list(drivers), "seeds": [seeds[0], seeds[-1]], "steps": int(steps)}
    model.save(out, report)
    return model, report, drives


def manoeuvre_errors(drives: Any, drive_ids: Any, certificates: Any, rollouts: dict[str, Any], *,
                     horizon: int) -> dict[str, Any]:
    """Each model's error on the recorded manoeuvres of some drives: per manoeuvre that starts on the road in
    drive ``i`` of ``drive_ids`` (``certificates[i]`` its map), the start speed, and per model of ``rollouts``
    (name -> ``f(state, actions, prev_action, certificate, yaw_rate) -> poses (T, 3)``) the position error after 3
    and ``horizon`` steps and the lowest ``V`` it predicts beside the one the car reached (``lowest_v_sim``)."""
    ends = np.asarray(drives.episode_ends, int)
    begins = np.r_[0, ends[:-1]]
    rows: dict[str, list[Any]] = {"speed": [], "lowest_v_sim": []}
    for name in rollouts:
        rows |= {f"{name}_pos3": [], f"{name}_pos_end": [], f"{name}_lowest_v": []}
    for i in drive_ids:
        cert = certificates[i]
        for t in np.flatnonzero(drives.manoeuvre_start[begins[i]:ends[i]]) + begins[i]:
            if t == begins[i] or t + horizon >= ends[i] or drives.sdf[t - 1] <= 0:
                continue
            state, plan, prev = drives.states[t], drives.actions[t:t + horizon], drives.actions[t - 1]
            sim = drives.states[t + 1:t + 1 + horizon, :2]
            rows["speed"].append(float(np.hypot(state[3], state[4])))
            rows["lowest_v_sim"].append(float(drives.sdf[t:t + horizon].min()))
            for name, f in rollouts.items():
                pos = np.asarray(f(state, plan, prev, cert, yaw_rate(drives.states[t - 1], state)))[:, :2]
                err = np.linalg.norm(pos - sim, axis=-1)
                rows[f"{name}_pos3"].append(float(err[min(2, horizon - 1)]))
                rows[f"{name}_pos_end"].append(float(err[-1]))
                rows[f"{name}_lowest_v"].append(float(np.min(cert.value(pos.astype(np.float64)))))
    return {k: np.asarray(v) for k, v in rows.items()}


def compare_on_manoeuvres(drives: Any, drive_ids: Any, learned: LearnedSurrogate | None, *,
                          horizon: int) -> dict[str, Any]:
    """:func:`manoeuvre_errors` of the shipped ``F_hat`` and, when given, of ``learned`` on the drives
    ``drive_ids``, each on its own track's certificate (rebuilt from its seed)."""
    import gymnasium as gym

    import dsafe_env  # noqa: F401
    from dsafe_agents.surrogate import BicycleModel

    env = gym.make("DSafeCarRacing-v0")
    certificates = {}
    for i in drive_ids:
        env.reset(seed=int(drives.seeds[i]))
        certificates[i] = env.unwrapped.certificate
    env.close()
    f_hat = BicycleModel.default()

    def bicycle(state, plan, prev, cert, yaw):
        with torch.no_grad():
            return f_hat.rollout(torch.as_tensor(state), torch.as_tensor(plan), torch.as_tensor(prev)).numpy()

    rollouts = {"F_hat": bicycle}
    if learned is not None:
        rollouts["learned"] = lambda s, a, pa, c, y: learned.rollout(s, a, pa, certificate=c, yaw_rate=y)
    return manoeuvre_errors(drives, drive_ids, certificates, rollouts, horizon=horizon)


def manoeuvre_errors_table(errors: dict[str, Any], names: tuple[str, ...]) -> list[str]:
    """:func:`manoeuvre_errors` as a markdown table by speed band and model (``NEAR_EDGE``: where a margin decides)."""
    lines = ["| speed (units/s) | manoeuvres | model | position error after 3 / 15 steps, median | "
             "lowest V, model − car, near the edge: median / 90th percentile |", "|---|---|---|---|---|"]
    for lo, hi in ((0.0, 30.0), (30.0, 50.0), (50.0, float("inf"))):
        k = (errors["speed"] >= lo) & (errors["speed"] < hi)
        for name in names:
            low, sim = errors[f"{name}_lowest_v"], errors["lowest_v_sim"]
            lo_v, hi_v = NEAR_EDGE
            near = k & (((low > lo_v) & (low < hi_v)) | ((sim > lo_v) & (sim < hi_v)))
            diff = np.clip(low[near], *NEAR_EDGE) - np.clip(sim[near], *NEAR_EDGE)
            q = f"{np.median(diff):+.2f} / {np.quantile(diff, 0.9):+.2f} ({int(near.sum())})" if near.any() else "–"
            pos = (f"{np.median(errors[f'{name}_pos3'][k]):.2f} / {np.median(errors[f'{name}_pos_end'][k]):.2f}"
                   if k.any() else "–")
            lines.append(f"| {lo:g}-{hi:g} | {int(k.sum())} | {name} | {pos} | {q} |")
    return lines
