"""Where jobs run: in this process, in spawned worker processes, or on a Ray cluster.

An :class:`Executor` says where (and with how many workers); :meth:`Executor.open` starts the
workers with the shared objects (the models) and gives a :class:`WorkerPool` that takes jobs one
at a time and gives back their outcomes as they finish. Every worker runs torch with one thread,
the fastest for small models on a shared CPU and the same numerics on every backend. The backends
are found by name in :data:`EXECUTORS` (:func:`make_executor`).
"""

from __future__ import annotations

import concurrent.futures as cf
import inspect
import os
import pickle
import re
import sys
import threading
import time
import traceback
from abc import ABC, abstractmethod
from collections import deque
from collections.abc import Callable, Hashable, Iterator
from contextlib import contextmanager
from dataclasses import dataclass
from importlib.util import find_spec
from typing import Any, ClassVar

JobFn = Callable[[Any, Any], Any]
"""A job function: ``fn(job, shared) -> result``, defined at module level (it is pickled by reference)."""

PARENT_POLL_S = 1.0  # how often a worker process checks that the process that started it is alive
TORCH_THREADS = 1
WORKER_JOIN_S = 10.0  # how long to wait for a terminated worker process to exit

_SHARED: Any = None  # in a worker process: the objects its pool was opened with

OK, ERROR, INTERRUPT = "ok", "error", "interrupt"
Outcome = tuple[str, Any]
"""``(OK, result)``, ``(ERROR, JobError)`` or ``(INTERRUPT, traceback text)``."""


@dataclass
class JobError:
    """How a job failed: the traceback as text, and the exception itself where it could be sent back."""

    text: str
    exception: BaseException | None = None

    @property
    def summary(self) -> str:
        """The traceback's last line (the exception and its message)."""
        lines = [ln for ln in self.text.strip().splitlines() if ln.strip()]
        return lines[-1].strip() if lines else "(no traceback)"


def _sendable(e: BaseException) -> BaseException | None:
    try:
        pickle.loads(pickle.dumps(e))
    except Exception:
        return None
    return e


def call_job(fn: JobFn, job: Any, shared: Any) -> Outcome:
    """Run one job and say how it ended; a KeyboardInterrupt is passed on as an outcome, not raised."""
    try:
        return OK, fn(job, shared)
    except Exception as e:
        return ERROR, JobError(traceback.format_exc(), _sendable(e))
    except KeyboardInterrupt:
        return INTERRUPT, traceback.format_exc()


def _torch_one_thread() -> None:
    import torch

    torch.set_num_threads(TORCH_THREADS)


def _exit_with_parent(parent: int) -> None:
    # A worker whose parent was killed (SIGKILL, OOM) would wait for work forever.
    while os.getppid() == parent:
        time.sleep(PARENT_POLL_S)
    os._exit(1)


def _init_process(shared: Any, parent: int) -> None:
    global _SHARED
    _torch_one_thread()
    _SHARED = shared
    threading.Thread(target=_exit_with_parent, args=(parent,), daemon=True).start()


def _process_call(fn: JobFn, job: Any) -> Outcome:
    return call_job(fn, job, _SHARED)


class WorkerPool(ABC):
    """Running workers: keep up to :attr:`capacity` jobs submitted, collect their outcomes as they finish.

    A pool may outlive a :func:`run_jobs` call that stopped early (an interrupt caught by the caller):
    the jobs it left running still end, and their outcomes come back tagged as that call tagged them.
    """

    capacity: int

    @property
    @abstractmethod
    def running(self) -> int:
        """Jobs submitted whose outcome has not been collected yet (at most :attr:`capacity`)."""

    @abstractmethod
    def submit(self, tag: Hashable, fn: JobFn, job: Any) -> None:
        """Start ``fn(job, shared)``; its outcome comes back from :meth:`next_done` with ``tag``."""

    @abstractmethod
    def next_done(self) -> tuple[Hashable, Outcome]:
        """Wait for one submitted job to end: ``(tag, outcome)``. A worker that died gives ERROR outcomes."""

    @abstractmethod
    def close(self) -> None:
        """Stop the workers (jobs still running are abandoned)."""


class Executor(ABC):
    """A backend and its resources; :meth:`open` starts its workers."""

    name: ClassVar[str]
    max_workers: ClassVar[int | None] = None  # the most workers the backend can have (None: no bound)

    @abstractmethod
    def start(self, shared: Any) -> WorkerPool:
        """Start the workers, each with ``shared`` (sent once per worker)."""

    @contextmanager
    def open(self, shared: Any = None) -> Iterator[WorkerPool]:
        """The running workers for the ``with`` block; they stop when it ends, also on an error."""
        pool = self.start(shared)
        try:
            yield pool
        finally:
            pool.close()


def _check_workers(workers: Any, backend: str) -> int | None:
    if workers is not None and (type(workers) is not int or workers < 1):
        raise ValueError(f"{backend} backend: workers must be an int >= 1 or None, got {workers!r}")
    return workers


EXECUTORS: dict[str, type[Executor]] = {}
"""Backend name -> executor class."""


def register(cls: type[Executor]) -> type[Executor]:
    """Class decorator: make ``cls`` a backend named ``cls.name``."""
    EXECUTORS[cls.name] = cls
    return cls


def as_executor(executor: Executor | str) -> Executor:
    """``executor`` itself, or the executor of a backend name (with its default options)."""
    return make_executor(executor) if isinstance(executor, str) else executor


def make_executor(backend: str, **options: Any) -> Executor:
    """The executor of ``backend`` (a name in :data:`EXECUTORS`) with its ``options`` (e.g. ``workers``, ``address``).

    Raises:
        ValueError: an unknown backend, or an option it does not take (with the options it takes), or a bad value.
    """
    if backend not in EXECUTORS:
        raise ValueError(f"unknown backend {backend!r}; expected one of {', '.join(EXECUTORS)}")
    cls = EXECUTORS[backend]
    takes = [p for p in inspect.signature(cls.__init__).parameters if p != "self"]
    extra = sorted(set(options) - set(takes))
    if extra:
        raise ValueError(f"backend {backend!r} takes no option {', '.join(extra)} (its options: {', '.join(takes)})")
    return cls(**options)


class _LocalPool(WorkerPool):
    capacity = 1

    def __init__(self, shared: Any) -> None:
        import torch

        self._shared = shared
        self._queue: deque[tuple[Hashable, JobFn, Any]] = deque()
        self._threads = torch.get_num_threads()
        torch.set_num_threads(TORCH_THREADS)

    @property
    def running(self) -> int:
        return len(self._queue)

    def submit(self, tag: Hashable, fn: JobFn, job: Any) -> None:
        self._queue.append((tag, fn, job))

    def next_done(self) -> tuple[Hashable, Outcome]:
        tag, fn, job = self._queue.popleft()
        return tag, call_job(fn, job, self._shared)

    def close(self) -> None:
        import torch

        torch.set_num_threads(self._threads)


@register
class LocalExecutor(Executor):
    """Jobs one after another in this process (torch on one thread while the pool is open)."""

    name = "local"
    max_workers = 1

    def __init__(self, workers: int | None = None) -> None:
        if (_check_workers(workers, self.name) or 1) > self.max_workers:
            raise ValueError(f"local backend runs one job at a time: workers must be 1, got {workers}")
        self.workers = 1

    def start(self, shared: Any) -> WorkerPool:
        return _LocalPool(shared)


class _ProcessPool(WorkerPool):
    def __init__(self, workers: int, shared: Any) -> None:
        self.capacity = workers
        self._shared = shared
        self._futures: dict[cf.Future, tuple[Hashable, cf.ProcessPoolExecutor]] = {}
        self._start()

    def _start(self) -> None:
        import multiprocessing as mp

        self._executor = cf.ProcessPoolExecutor(self.capacity, mp_context=mp.get_context("spawn"),
                                                initializer=_init_process, initargs=(self._shared, os.getpid()))
        self._broken = False

    @property
    def running(self) -> int:
        return len(self._futures)

    def submit(self, tag: Hashable, fn: JobFn, job: Any) -> None:
        if self._broken:  # a worker died: every job of that pool has failed; start fresh workers
            self._executor.shutdown(wait=False, cancel_futures=True)
            self._start()
        self._futures[self._executor.submit(_process_call, fn, job)] = tag, self._executor

    def next_done(self) -> tuple[Hashable, Outcome]:
        done = next(iter(cf.wait(self._futures, return_when=cf.FIRST_COMPLETED).done))
        tag, executor = self._futures.pop(done)
        error = done.exception()
        if error is None:
            return tag, done.result()
        if isinstance(error, cf.process.BrokenProcessPool):
            self._broken = self._broken or executor is self._executor  # not when it was an earlier, replaced pool
            return tag, (ERROR, JobError(f"a worker process died while this job was running or queued: {error!r}"))
        return tag, (ERROR, JobError("".join(traceback.format_exception(error)), error))

    def close(self) -> None:
        if not self._futures:
            self._executor.shutdown(wait=True)
            return
        # Abandoned jobs (an interrupt, an error): end their workers rather than wait for them.
        procs = list((getattr(self._executor, "_processes", None) or {}).values())
        self._executor.shutdown(wait=False, cancel_futures=True)
        for proc in procs:
            proc.terminate()
        for proc in procs:
            proc.join(WORKER_JOIN_S)
        self._futures.clear()


@register
class ProcessExecutor(Executor):
    """Jobs in ``workers`` spawned processes (default: one per CPU); ``shared`` is sent once to each."""

    name = "processes"

    def __init__(self, workers: int | None = None) -> None:
        self.workers = _check_workers(workers, self.name) or os.cpu_count() or 1

    def start(self, shared: Any) -> WorkerPool:
        return _ProcessPool(self.workers, shared)


RAY_CLIENT = "ray://"
RAY_NEW_LOCAL = "local"  # ray.init's address for a new instance, even where a cluster runs on this machine
RAY_ADDRESS = re.compile(r"^(auto|ray://[^\s/:]+:\d+|[^\s/:]+:\d+)$")


def import_ray() -> Any:
    """The ``ray`` module (raises ImportError saying how to install it)."""
    try:
        import ray
    except ImportError as e:
        raise ImportError('the ray backend needs Ray: pip install "diffusion-safe[ray]"') from e
    return ray


class _RayWorker:
    """A Ray actor: holds the shared objects, runs jobs one at a time."""

    def __init__(self, shared: Any) -> None:
        _torch_one_thread()
        self._shared = shared

    def run(self, fn: JobFn, job: Any) -> bytes:
        # Pickled here, so that the driver gets its own writable arrays (as from a worker process), not
        # read-only views into Ray's object store.
        outcome = call_job(fn, job, self._shared)
        try:
            return pickle.dumps(outcome)
        except Exception:
            return pickle.dumps((ERROR, JobError(f"the job's result cannot be pickled:\n{traceback.format_exc()}")))


class _RayPool(WorkerPool):
    def __init__(self, ray: Any, workers: int, shared: Any, *, owns_ray: bool) -> None:
        self._ray = ray
        self._owns_ray = owns_ray
        self.capacity = workers
        self._shared = ray.put(shared)  # once in the object store; each actor deserializes it once
        self._actor = ray.remote(num_cpus=1, max_restarts=0, max_task_retries=0)(_RayWorker)  # retries are ours
        self._idle = [self._actor.remote(self._shared) for _ in range(workers)]
        self._running: dict[Any, tuple[Hashable, Any]] = {}

    @property
    def running(self) -> int:
        return len(self._running)

    def submit(self, tag: Hashable, fn: JobFn, job: Any) -> None:
        actor = self._idle.pop()
        self._running[actor.run.remote(fn, job)] = (tag, actor)

    def next_done(self) -> tuple[Hashable, Outcome]:
        (ref,), _ = self._ray.wait(list(self._running), num_returns=1)
        tag, actor = self._running.pop(ref)
        try:
            outcome = pickle.loads(self._ray.get(ref))
        except self._ray.exceptions.RayActorError as e:  # the actor died: a new one takes its place
            self._ray.kill(actor)
            actor = self._actor.remote(self._shared)
            outcome = ERROR, JobError(f"{type(e).__name__}: {e}")
        except self._ray.exceptions.RayError as e:
            outcome = ERROR, JobError(f"{type(e).__name__}: {e}")
        self._idle.append(actor)
        return tag, outcome

    def close(self) -> None:
        for actor in self._idle + [a for _, a in self._running.values()]:
            self._ray.kill(actor)
        self._running.clear()
        if self._owns_ray:
            self._ray.shutdown()


@register
class RayExecutor(Executor):
    """Jobs on Ray actors, one CPU each (``workers``, default: every CPU of the cluster).

    ``address``: None starts a local Ray instance (``workers`` CPUs, default this machine's; its
    workers get this process's ``sys.path``) unless this process is already connected to Ray;
    ``"auto"`` joins the cluster that ``ray start`` started on this machine; ``"ray://host:port"``
    connects through Ray Client; ``"host:port"`` joins a cluster by its GCS address. On a cluster,
    the project must be installed on every node. Ray is imported only when the workers start.
    """

    name = "ray"

    def __init__(self, workers: int | None = None, address: str | None = None) -> None:
        self.workers = _check_workers(workers, self.name)
        if address is not None and (not isinstance(address, str) or not RAY_ADDRESS.match(address)):
            raise ValueError(f"ray address must be None, 'auto', 'ray://host:port' or 'host:port', got {address!r}")
        self.address = address

    def start(self, shared: Any) -> WorkerPool:
        ray = import_ray()
        if self.address is not None and self.address.startswith(RAY_CLIENT) and find_spec("grpc") is None:
            raise ImportError(f'ray address {self.address!r} needs Ray Client: pip install "diffusion-safe[ray]" '
                              f'(or "ray[client]")')
        owns_ray = not ray.is_initialized()
        if owns_ray:
            if self.address is None:  # workers on this machine import what this process imports, as spawned ones do
                path = os.pathsep.join(p or os.getcwd() for p in sys.path)
                ray.init(address=RAY_NEW_LOCAL, num_cpus=self.workers or os.cpu_count() or 1, include_dashboard=False,
                         runtime_env={"env_vars": {"PYTHONPATH": path}})
            else:
                ray.init(address=self.address)
        workers = self.workers or max(1, int(ray.cluster_resources().get("CPU", 1)))
        return _RayPool(ray, workers, shared, owns_ray=owns_ray)
