"""How a sweep of episodes runs: on which backend, with how many workers, and where finished episodes are kept.

The benchmark, the trigger calibration and the drives all hand their episodes to :func:`run_sweep`. It
runs them through :mod:`dsafe_agents.executors` (``local``, ``processes`` or ``ray``), writes
each finished episode into a job store as it arrives (``SweepOptions.store``), and on a rerun of the same
sweep skips what is stored: an interrupted sweep resumes. A failing episode is reported and retried; the
others are kept. Results do not depend on the backend or the number of workers (every episode takes its
randomness from its own seed).
"""

from __future__ import annotations

import hashlib
from collections.abc import Callable, Iterable
from contextlib import nullcontext
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from dsafe_agents import configuration
from dsafe_agents.executors import JobStore, make_executor, run_jobs

RETRIES = 1  # a failing episode is run once more before it is reported as failed


@dataclass(frozen=True)
class SweepOptions:
    """How a sweep runs (never what it computes).

    Attributes:
        backend: ``"local"`` (this process), ``"processes"`` (a pool of spawned processes) or ``"ray"``.
        workers: worker processes (``local``: 1); ``None`` lets ``processes`` use the CPU count and ``ray`` the
            cluster's CPUs.
        address: ``ray`` only: ``None`` starts a local instance, ``"auto"`` or ``"ray://host:port"`` connects.
        store: a folder that keeps every finished episode; a rerun with the same folder resumes (None: none).
        progress: show a progress bar.
    """

    backend: str = "processes"
    workers: int | None = 2
    address: str | None = None
    store: Path | None = None
    progress: bool = True

    def executor(self) -> Any:
        """The executor of these options (ValueError naming a bad backend or option)."""
        options: dict[str, Any] = {"workers": self.workers}
        if self.address is not None:
            options["address"] = self.address
        return make_executor(self.backend, **options)

    @classmethod
    def for_workers(cls, workers: int, **kw: Any) -> SweepOptions:
        """In this process for one worker, else a process pool of ``workers``."""
        return cls(backend="local" if workers == 1 else "processes", workers=workers, **kw)


def models_fingerprint(models: Iterable[Any]) -> str:
    """A sha256 over the models' tensors: a store of episodes is only resumed with the same models."""
    import torch

    h = hashlib.sha256()
    for m in models:
        state = m.state_dict() if isinstance(m, torch.nn.Module) else {}
        for name in sorted(state):
            t = state[name].detach().cpu().contiguous()
            h.update(name.encode())
            h.update(t.numpy().tobytes() if t.dtype != torch.bfloat16 else t.float().numpy().tobytes())
    return h.hexdigest()


def run_sweep(fn: Callable[[Any, Any], Any], jobs: list[tuple[Any, Any]], shared: Any, options: SweepOptions, *,
              config: Any, desc: str) -> dict[Any, Any]:
    """``{key: fn(job, shared)}`` for every ``(key, job)``, through the options' executor and store.

    ``config`` identifies the sweep (a dataclass or plain values): a store made for another config is refused.
    """
    plain = configuration.to_dict(config) if configuration.is_config(config) else dict(config)
    plain.pop("workers", None)  # how many workers ran it does not change a result
    fingerprint = {"config": plain, "models": models_fingerprint(shared or ())}
    store = JobStore(options.store, config=fingerprint) if options.store is not None else nullcontext()
    results = {}
    with store as s:
        for key, result in run_jobs(fn, jobs, executor=options.executor(), shared=shared,
                                    store=s if options.store is not None else None, retries=RETRIES,
                                    progress=options.progress, desc=desc, unit="episode"):
            results[key] = result
    return results
