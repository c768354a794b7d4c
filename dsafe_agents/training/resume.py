"""Resumable training: the full state of a training loop, saved atomically and restored exactly.

A loop given a :class:`TrainCheckpoint` saves, every ``every`` steps, after the last step and
when a SIGINT / SIGTERM arrives (at the end of the step it interrupts), one file
(``train_state.pt``, a checkpoint with its tensor digest, :mod:`dsafe_agents.models.checkpoint`)
holding the model's weights, the EMA weights and update count, the optimiser and LR-scheduler
states, the completed step count, the loop's history and running sums, and every random state
the run draws from: torch's global generator, numpy's and Python's global ones, and the loop's
own ``torch.Generator`` (batch order, diffusion steps and noise). A rerun with the same checkpoint
continues after the last saved step and ends on the same weights, bit for bit, as a run that was
never stopped (with the same torch thread count). The state also records the run's identity
(the loop's settings, the model's config, digests of the training data, and whatever the caller
adds, e.g. the store's path); a resume whose identity differs is refused, naming the field.
"""

from __future__ import annotations

import hashlib
import json
import random
import signal
import threading
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from dataclasses import asdict, dataclass, field, is_dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch

from dsafe_agents.models.checkpoint import load_checkpoint, save_checkpoint

TRAIN_STATE_FORMAT = "dsafe-train-state"
TRAIN_STATE_VERSION = 1
TRAIN_STATE_FILE = "train_state.pt"
DEFAULT_EVERY = 200  # steps between saves: a few seconds of CPU work on these models, one save is ~0.1 s
STOP_SIGNALS = (signal.SIGINT, signal.SIGTERM)


class ResumeError(ValueError):
    """A saved training state that cannot be continued: of another run (setting, model or data), or damaged."""


class TrainingInterrupted(KeyboardInterrupt):
    """A SIGINT / SIGTERM stopped a training loop at the end of a step, after its state was saved."""

    def __init__(self, step: int, total: int, path: Path, signum: int) -> None:
        self.step, self.total, self.path, self.signum = step, total, Path(path), signum
        super().__init__(f"training stopped by {signal.Signals(signum).name} after step {step} of {total}; "
                         f"its state is in {path}: run the same command again to continue")


@dataclass
class TrainCheckpoint:
    """Where a training loop keeps its state, how often it saves it, and the run it belongs to.

    Attributes:
        path: the state file (e.g. ``<run folder>/train_state.pt``).
        every: save after every ``every`` steps (0: only after the last step and at an interrupt).
        run: the run's identity beyond the loop's settings, the model's config and the data
            (e.g. the store's path, the encoder's weights); JSON-like values.
        resume: continue from the state at ``path`` if there is one; ``False`` starts over
            (the old state is replaced at the first save).
    """

    path: Path
    every: int = DEFAULT_EVERY
    run: dict[str, Any] = field(default_factory=dict)
    resume: bool = True

    def __post_init__(self) -> None:
        self.path = Path(self.path)
        if isinstance(self.every, bool) or int(self.every) != self.every or self.every < 0:
            raise ValueError(f"checkpoint every must be an integer >= 0 (steps), got {self.every!r}")

    def discard(self) -> None:
        """Remove the saved state (once the run's final outputs are written)."""
        self.path.unlink(missing_ok=True)


# ------------------------------------------------------------------ identity
def _plain(obj: Any) -> Any:
    """A JSON round trip (tuples become lists), so that a saved identity compares equal to a fresh one."""
    return json.loads(json.dumps(obj, default=repr))


def config_dict(model: Any) -> Any:
    """The model's config as plain data (``config.to_dict()`` or the dataclass' fields)."""
    cfg = getattr(model, "config", None)
    if hasattr(cfg, "to_dict"):
        return cfg.to_dict()
    return asdict(cfg) if is_dataclass(cfg) else repr(cfg)


def data_digest(*arrays: Any) -> str:
    """blake2b over arrays / tensors (dtype, shape and bytes): the identity of the training data."""
    h = hashlib.blake2b(digest_size=16)
    for a in arrays:
        if a is None:
            h.update(b"none|")
            continue
        t = torch.as_tensor(a) if not isinstance(a, np.ndarray) else torch.from_numpy(np.ascontiguousarray(a))
        flat = t.detach().contiguous().reshape(-1)
        h.update(f"{t.dtype}|{tuple(t.shape)}|".encode())
        if flat.numel():
            h.update(flat.view(torch.uint8).numpy())
    return h.hexdigest()


def _first_difference(saved: Any, now: Any, name: str = "") -> tuple[str, Any, Any] | None:
    if isinstance(saved, dict) and isinstance(now, dict):
        for k in list(saved) + [k for k in now if k not in saved]:
            sub = f"{name}.{k}" if name else str(k)
            if k not in saved or k not in now:
                return sub, saved.get(k, "<absent>"), now.get(k, "<absent>")
            d = _first_difference(saved[k], now[k], sub)
            if d is not None:
                return d
        return None
    return None if saved == now else (name, saved, now)


# ------------------------------------------------------------------ random states
def rng_state(generator: torch.Generator | None) -> dict[str, Any]:
    """Every random state a training step may draw from, as tensors and plain values."""
    _, keys, pos, has_gauss, cached = np.random.get_state()
    py_version, py_state, py_gauss = random.getstate()
    return {
        "torch": torch.get_rng_state(),
        "generator": None if generator is None else generator.get_state(),
        "numpy": {"keys": torch.from_numpy(np.asarray(keys, dtype=np.int64)), "pos": int(pos),
                  "has_gauss": int(has_gauss), "cached_gaussian": float(cached)},
        "python": {"version": py_version, "state": torch.tensor(py_state, dtype=torch.int64), "gauss": py_gauss},
    }


def set_rng_state(state: dict[str, Any], generator: torch.Generator | None) -> None:
    """Restore what :func:`rng_state` captured."""
    torch.set_rng_state(state["torch"])
    if generator is not None and state["generator"] is not None:
        generator.set_state(state["generator"])
    n = state["numpy"]
    np.random.set_state(("MT19937", n["keys"].numpy().astype(np.uint32), n["pos"], n["has_gauss"],
                         n["cached_gaussian"]))
    p = state["python"]
    random.setstate((p["version"], tuple(int(v) for v in p["state"].tolist()), p["gauss"]))


# ------------------------------------------------------------------ interrupts
class _StopRequest:
    signum: int | None = None


@contextmanager
def _deferred_stop(active: bool) -> Iterator[_StopRequest]:
    """Turn the first SIGINT / SIGTERM into a request that the loop honours at the end of the step (a
    second SIGINT stops at once); outside the main thread, or when not ``active``, signals are untouched."""
    req = _StopRequest()
    if not active or threading.current_thread() is not threading.main_thread():
        yield req
        return
    previous = {s: signal.getsignal(s) for s in STOP_SIGNALS}

    def handler(signum: int, frame: Any) -> None:
        if req.signum is not None and signum == signal.SIGINT:
            raise KeyboardInterrupt
        req.signum = signum

    for s in STOP_SIGNALS:
        signal.signal(s, handler)
    try:
        yield req
    finally:
        for s, h in previous.items():
            signal.signal(s, h)


# ------------------------------------------------------------------ the session
@dataclass
class TrainingSession:
    """One run of a training loop under a :class:`TrainCheckpoint` (or none: then it does nothing).

    ``modules`` are the stateful parts (``model``, ``ema``, ``optimizer``, ``scheduler``),
    ``generator`` the loop's generator and ``identity`` what a resumed state must match.
    """

    checkpoint: TrainCheckpoint | None
    total: int
    model: torch.nn.Module
    ema: Any
    optimizer: torch.optim.Optimizer
    scheduler: Any
    generator: torch.Generator | None
    identity: dict[str, Any] = field(default_factory=dict)
    resumed_at: int | None = None

    def restore(self) -> tuple[int, dict[str, Any] | None]:
        """Load the saved state if there is one to resume: ``(completed steps, loop variables)``, else ``(0, None)``.

        Raises:
            ResumeError: naming the file and the first field of the run's identity that differs, or
                a damaged state file (unreadable, digest mismatch) or one that does not fit the model.
        """
        ck = self.checkpoint
        if ck is None or not ck.resume or not ck.path.exists():
            return 0, None
        try:
            s = load_checkpoint(ck.path, TRAIN_STATE_FORMAT, TRAIN_STATE_VERSION)
        except ValueError as e:
            raise ResumeError(f"cannot resume: {e}") from e
        diff = _first_difference(s["identity"], _plain(self.identity))
        if diff is not None:
            name, old, new = diff
            raise ResumeError(f"{ck.path}: the saved training state is of another run: {name} is {old!r} there and "
                             f"{new!r} here: rerun with the saved settings to continue it")
        step = int(s["step"])
        if not 0 <= step <= self.total:
            raise ResumeError(f"{ck.path}: saved at step {step}, outside 0..{self.total}")
        try:
            self.model.load_state_dict(s["model"])
            self.ema.model.load_state_dict(s["ema"])
            self.optimizer.load_state_dict(s["optimizer"])
            self.scheduler.load_state_dict(s["scheduler"])
        except (KeyError, ValueError, RuntimeError) as e:
            raise ResumeError(f"{ck.path}: the saved training state does not fit this model: {e}") from e
        self.ema.updates = int(s["ema_updates"])
        set_rng_state(s["rng"], self.generator)
        self.resumed_at = step
        return step, s["loop"]

    def save(self, step: int, loop: dict[str, Any]) -> None:
        """Write the state after ``step`` completed steps (atomic)."""
        if self.checkpoint is None:
            return
        save_checkpoint({
            "format": TRAIN_STATE_FORMAT, "format_version": TRAIN_STATE_VERSION, "identity": _plain(self.identity),
            "step": step, "total": self.total,
            "model": self.model.state_dict(), "ema": self.ema.model.state_dict(), "ema_updates": self.ema.updates,
            "optimizer": self.optimizer.state_dict(), "scheduler": self.scheduler.state_dict(),
            "rng": rng_state(self.generator), "loop": loop,
        }, self.checkpoint.path)

    @contextmanager
    def steps(self, loop: Callable[[], dict[str, Any]]) -> Iterator[Callable[[int], None]]:
        """Run the loop's steps: yields ``done(step)``, to call once step ``step`` (0-based) has completed;
        ``loop()`` gives the loop's variables to save.

        ``done`` saves when a save is due (every ``every`` steps, the last step) or a stop was
        requested, and then raises :class:`TrainingInterrupted` for a stop.
        """
        ck = self.checkpoint
        with _deferred_stop(ck is not None) as req:
            def done(step: int) -> None:
                n = step + 1
                if ck is None:
                    return
                if req.signum is not None or n == self.total or (ck.every and n % ck.every == 0):
                    self.save(n, loop())
                if req.signum is not None:
                    raise TrainingInterrupted(n, self.total, ck.path, req.signum)

            yield done
            if ck is not None and req.signum is not None:  # a stop after the last step: its state is saved
                raise TrainingInterrupted(self.total, self.total, ck.path, req.signum)
