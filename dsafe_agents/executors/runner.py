"""Run many independent jobs (episodes, drives) on any backend, keeping each result as it arrives."""

from __future__ import annotations

import sys
from collections import deque
from collections.abc import Iterable, Iterator, Mapping
from contextlib import ExitStack
from typing import Any

from dsafe_agents.executors.backends import (
    INTERRUPT,
    OK,
    Executor,
    JobError,
    JobFn,
    WorkerPool,
    as_executor,
)
from dsafe_agents.executors.store import JobKey, JobStore, canonical_key


class JobsFailed(RuntimeError):
    """Jobs that failed every attempt; raised once all the other jobs have finished (and been stored).

    ``failures`` maps each failed job's key to its last traceback (text).
    """

    def __init__(self, failures: dict[JobKey, str]) -> None:
        self.failures = dict(failures)
        lines = [f"  {k!r}: {JobError(t).summary}" for k, t in self.failures.items()]
        super().__init__(f"{len(self.failures)} job(s) failed after all their attempts:\n" + "\n".join(lines))


def _job_list(jobs: Mapping[JobKey, Any] | Iterable[tuple[JobKey, Any]]) -> list[tuple[JobKey, Any]]:
    pairs = list(jobs.items() if isinstance(jobs, Mapping) else jobs)
    seen: set[str] = set()
    for pair in pairs:
        if not isinstance(pair, tuple) or len(pair) != 2:
            raise TypeError(f"jobs must be a mapping key -> job or (key, job) pairs, got the item {pair!r}")
        text = canonical_key(pair[0])
        if text in seen:
            raise ValueError(f"job key {pair[0]!r} is given twice; every job needs its own key")
        seen.add(text)
    return pairs


class _InOrder:
    """Hands items back in their jobs' order, as soon as every earlier job has ended (failed jobs leave gaps)."""

    def __init__(self, n: int) -> None:
        self._items: dict[int, tuple[JobKey, Any] | None] = {}
        self._next = 0
        self._n = n

    def add(self, index: int, item: tuple[JobKey, Any] | None) -> Iterator[tuple[JobKey, Any]]:
        self._items[index] = item
        while self._next < self._n and self._next in self._items:
            out = self._items.pop(self._next)
            self._next += 1
            if out is not None:
                yield out


def _report(message: str) -> None:
    from tqdm import tqdm

    tqdm.write(message, file=sys.stderr)


def run_jobs(
    fn: JobFn,
    jobs: Mapping[JobKey, Any] | Iterable[tuple[JobKey, Any]],
    *,
    executor: Executor | WorkerPool | str = "local",
    shared: Any = None,
    store: JobStore | None = None,
    retries: int = 1,
    progress: bool = True,
    ordered: bool = False,
    fail_fast: bool = False,
    desc: str = "jobs",
    unit: str = "job",
) -> Iterator[tuple[JobKey, Any]]:
    """Yield ``(key, fn(job, shared))`` for every job: those already in ``store`` first, then the rest as they finish.

    Args:
        fn: a module-level function ``fn(job, shared) -> result``; it must draw its randomness from the
            job (a seed in it), never from process-global RNG state, so that every backend gives the same results.
        jobs: a mapping ``key -> job`` or ``(key, job)`` pairs; a key is a str, an int or a tuple of str and int,
            unique, and names the same work in every run of the sweep (it is how a store knows a job is done).
        executor: an :class:`Executor` (its workers start for this call, only if some job is not done yet),
            an open :class:`WorkerPool` (kept open, for several calls on the same workers), or a backend name.
        shared: what every worker gets once (the models); with an open pool it was given to ``open``.
        store: each finished result is written there as it arrives, and jobs already there are not run again.
        retries: how many more times a job that raised is run before it counts as failed.
        progress: a tqdm bar (jobs resumed from the store count as done from the start).
        ordered: yield in the jobs' order instead of as they finish.
        fail_fast: on the first job that fails all its attempts, stop and raise its exception
            (with the worker's traceback as a note) instead of going on with the others.
        desc, unit: the bar's label and unit.

    Raises:
        JobsFailed: after every other job has finished and been yielded, naming the jobs that failed.
        KeyboardInterrupt: this process or a job was interrupted; what finished before is in ``store``.
        TypeError: ``fn`` returned what ``store`` cannot keep (see :mod:`.codec`).
    """
    pairs = _job_list(jobs)  # checked here, when called, not at the first result
    if type(retries) is not int or retries < 0:
        raise ValueError(f"retries must be an int >= 0, got {retries!r}")
    if isinstance(executor, WorkerPool) and shared is not None:
        raise ValueError("shared objects go to Executor.open() when the pool is opened, not to run_jobs with a pool")
    return _run(fn, pairs, executor=as_executor(executor), shared=shared, store=store, retries=retries,
                progress=progress, ordered=ordered, fail_fast=fail_fast, desc=desc, unit=unit)


def _run(fn: JobFn, pairs: list[tuple[JobKey, Any]], *, executor: Executor | WorkerPool, shared: Any,
         store: JobStore | None, retries: int, progress: bool, ordered: bool, fail_fast: bool, desc: str,
         unit: str) -> Iterator[tuple[JobKey, Any]]:
    from tqdm import tqdm

    done = [store is not None and key in store for key, _ in pairs]
    order = _InOrder(len(pairs)) if ordered else None
    bar = tqdm(total=len(pairs), initial=sum(done), desc=desc, unit=unit, disable=not progress)

    def emit(index: int, item: tuple[JobKey, Any] | None) -> Iterator[tuple[JobKey, Any]]:
        if order is not None:
            yield from order.add(index, item)
        elif item is not None:
            yield item

    failures: dict[JobKey, str] = {}
    with ExitStack() as stack:
        stack.callback(bar.close)
        for i, (key, _) in enumerate(pairs):
            if done[i]:
                yield from emit(i, (key, store.get(key)))
        pending = deque(i for i in range(len(pairs)) if not done[i])
        if pending:
            pool = executor if isinstance(executor, WorkerPool) else stack.enter_context(executor.open(shared))
            for index, item in _drive(fn, pairs, pending, pool, store=store, retries=retries, bar=bar,
                                      failures=failures, fail_fast=fail_fast):
                yield from emit(index, item)
    if failures:
        raise JobsFailed(failures)


def _drive(fn: JobFn, pairs: list[tuple[JobKey, Any]], pending: deque[int], pool: WorkerPool, *,
           store: JobStore | None, retries: int, bar: Any, failures: dict[JobKey, str],
           fail_fast: bool) -> Iterator[tuple[int, tuple[JobKey, Any] | None]]:
    """Keep ``pool`` full until every pending job has ended; yield ``(index, (key, result) or None if failed)``."""
    attempts = [0] * len(pairs)
    token = object()  # tags this call's jobs apart from any an earlier, interrupted call left in the pool
    ours = 0
    while pending or ours:
        while pending and pool.running < pool.capacity:
            i = pending.popleft()
            pool.submit((token, i), fn, pairs[i][1])
            ours += 1
        (owner, i), (status, value) = pool.next_done()
        if owner is not token:
            continue
        ours -= 1
        attempts[i] += 1
        key = pairs[i][0]
        if status == OK:
            if store is not None:
                store.put(key, value)
            bar.update()
            yield i, (key, value)
        elif status == INTERRUPT:
            raise KeyboardInterrupt(f"job {key!r} was interrupted:\n{value}")
        elif attempts[i] <= retries:
            _report(f"job {key!r} failed (attempt {attempts[i]} of {retries + 1}), running it again: {value.summary}")
            pending.append(i)
        else:
            _report(f"job {key!r} failed all {attempts[i]} attempts: {value.summary}")
            if fail_fast and value.exception is not None:
                remote = value.exception.__traceback__ is None  # raised in another process: show where
                tail = f"; the worker's traceback:\n{value.text}" if remote else ""
                value.exception.add_note(f"in job {key!r}{tail}")
                raise value.exception
            if fail_fast:
                raise JobsFailed({key: value.text})
            failures[key] = value.text
            if store is not None:
                store.record_failure(key, attempts=attempts[i], error=value.text)
            bar.set_postfix(failed=len(failures))
            yield i, None
