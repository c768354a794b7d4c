"""Run a sweep's jobs (episodes, drives) on one backend of several, resumably.

    from dsafe_agents.executors import JobStore, make_executor, run_jobs

    with JobStore("runs/sweep/store", config=config) as store:
        for key, result in run_jobs(episode, jobs, executor=make_executor("processes", workers=2),
                                    shared=models, store=store):
            ...

Backends (:data:`EXECUTORS`): ``local`` (this process), ``processes`` (spawned worker processes),
``ray`` (a local Ray instance or a cluster; ``pip install "diffusion-safe[ray]"``). See docs/scaling.md.
"""

from dsafe_agents.executors.backends import (
    EXECUTORS,
    Executor,
    JobError,
    JobFn,
    LocalExecutor,
    ProcessExecutor,
    RayExecutor,
    WorkerPool,
    as_executor,
    make_executor,
    register,
)
from dsafe_agents.executors.runner import JobsFailed, run_jobs
from dsafe_agents.executors.store import JobKey, JobStore, StoreMismatchError, config_fingerprint

__all__ = [
    "EXECUTORS",
    "Executor",
    "JobError",
    "JobFn",
    "JobKey",
    "JobStore",
    "JobsFailed",
    "LocalExecutor",
    "ProcessExecutor",
    "RayExecutor",
    "StoreMismatchError",
    "WorkerPool",
    "as_executor",
    "config_fingerprint",
    "make_executor",
    "register",
    "run_jobs",
]
