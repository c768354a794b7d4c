"""Episodes in worker processes that share one set of models (the benchmark, the trigger calibration).

Each worker (or this process, with one worker) runs torch with one thread, the fastest for these
small models on a shared CPU; job functions read the models with :func:`worker_models`.
"""

from __future__ import annotations

from collections.abc import Callable, Iterable, Iterator
from contextlib import contextmanager
from typing import Any

_MODELS: Any = None


def _init(models: Any) -> None:
    import torch

    global _MODELS
    torch.set_num_threads(1)
    _MODELS = models


def worker_models() -> Any:
    """The models handed to :func:`model_pool`, inside a job."""
    return _MODELS


@contextmanager
def model_pool(models: Any, workers: int, ordered: bool = False) -> Iterator[Callable[[Callable, Iterable], Iterator]]:
    """Yield ``run(fn, jobs)``: the results of ``fn(job)`` for each job, computed in ``workers`` spawned processes.

    ``ordered`` keeps the jobs' order; otherwise results come as they finish. With ``workers == 1`` the jobs
    run in this process. ``fn`` must be a module-level function (it is pickled).
    """
    if workers == 1:
        _init(models)
        yield lambda fn, jobs: map(fn, jobs)
        return
    import multiprocessing as mp

    pool = mp.get_context("spawn").Pool(workers, initializer=_init, initargs=(models,))
    try:
        yield (lambda fn, jobs: pool.imap(fn, jobs)) if ordered else (lambda fn, jobs: pool.imap_unordered(fn, jobs))
    finally:
        pool.close()
        pool.join()
