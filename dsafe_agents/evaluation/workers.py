"""Episodes in worker processes that share one set of models (the benchmark, the trigger calibration).

A thin layer over :mod:`dsafe_agents.executors` for job functions that take the job alone
and read the models with :func:`worker_models`. Each worker (or this process, with one worker) runs
torch with one thread, the fastest for these small models on a shared CPU.
"""

from __future__ import annotations

from collections.abc import Callable, Iterable, Iterator
from contextlib import contextmanager
from typing import Any

from dsafe_agents.executors import make_executor, run_jobs

_MODELS: Any = None


def worker_models() -> Any:
    """The models handed to :func:`model_pool`, inside a job."""
    return _MODELS


def _call_with_models(task: tuple[Callable[[Any], Any], Any], models: Any) -> Any:
    global _MODELS
    fn, job = task
    _MODELS = models
    return fn(job)


@contextmanager
def model_pool(models: Any, workers: int, ordered: bool = False) -> Iterator[Callable[[Callable, Iterable], Iterator]]:
    """Yield ``run(fn, jobs)``: the results of ``fn(job)`` for each job, computed in ``workers`` spawned processes.

    ``ordered`` keeps the jobs' order; otherwise results come as they finish. With ``workers == 1`` the jobs
    run in this process. ``fn`` must be a module-level function (it is pickled). A job that raises stops
    the run with its exception (no retry, nothing stored).
    """
    if type(workers) is not int or workers < 1:
        raise ValueError(f"workers must be an int >= 1, got {workers!r}")
    executor = make_executor("local" if workers == 1 else "processes", workers=workers)
    with executor.open(models) as pool:

        def run(fn: Callable[[Any], Any], jobs: Iterable[Any]) -> Iterator[Any]:
            tasks = [(i, (fn, job)) for i, job in enumerate(jobs)]
            for _, result in run_jobs(_call_with_models, tasks, executor=pool, retries=0, progress=False,
                                      ordered=ordered, fail_fast=True):
                yield result

        yield run
