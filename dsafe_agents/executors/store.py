"""A folder that keeps each finished job's result, so that an interrupted sweep resumes where it stopped.

Layout of a store folder::

    manifest.json              {"format": 1, "fingerprint": sha256 of the sweep's config, "config": the config}
    jobs/<slug>.<hash>.npz     one finished job: its key and its result (see :mod:`.codec`)
    failed/<slug>.<hash>.json  one job that failed all its attempts: key, attempts, traceback
    .lock                      held (flock) by the one process that has the store open

``<hash>`` is the first 16 hex digits of the SHA-256 of the key's canonical JSON, ``<slug>`` the key's
parts joined by ``_`` (letters, digits and ``.=+-`` kept, the rest ``_``, 64 characters at most), only
there to be read by a person. Every file is written to a temporary name, synced and renamed, so a
crash or a kill leaves each job either fully written or absent.
"""

from __future__ import annotations

import dataclasses
import fcntl
import hashlib
import json
import os
import re
from pathlib import Path
from typing import Any

from dsafe_agents.executors import codec

STORE_FORMAT = 1
MANIFEST = "manifest.json"
JOBS_DIR = "jobs"
FAILED_DIR = "failed"
LOCK = ".lock"
SLUG_CHARS = 64
HASH_CHARS = 16

JobKey = str | int | tuple[str | int, ...]


class StoreMismatchError(ValueError):
    """A job store was made for a sweep with another config."""


def canonical_key(key: Any) -> str:
    """The canonical JSON of a job key: a str, an int, or a tuple of str and int.

    Raises:
        TypeError: ``key`` is of another type (a bool, a float, a list, ...).
    """
    parts = key if type(key) is tuple else (key,)
    if not parts or any(type(p) not in (str, int) for p in parts):
        raise TypeError(f"a job key must be a str, an int or a non-empty tuple of str and int, got {key!r}")
    return json.dumps(list(key) if type(key) is tuple else key, ensure_ascii=False)


def _key_from_canonical(text: str) -> JobKey:
    value = json.loads(text)
    return tuple(value) if isinstance(value, list) else value


def key_filename(key: JobKey) -> str:
    """The file stem of ``key`` in a store: ``<slug>.<hash>``."""
    text = canonical_key(key)
    parts = key if type(key) is tuple else (key,)
    slug = re.sub(r"[^A-Za-z0-9.=+-]+", "_", "_".join(str(p) for p in parts))[:SLUG_CHARS]
    return f"{slug}.{hashlib.sha256(text.encode('utf-8')).hexdigest()[:HASH_CHARS]}"


def _jsonable(value: Any, where: str = "config") -> Any:
    if dataclasses.is_dataclass(value) and not isinstance(value, type):
        return {f.name: _jsonable(getattr(value, f.name), f"{where}.{f.name}") for f in dataclasses.fields(value)}
    if value is None or type(value) in (bool, int, float, str):
        return value
    if isinstance(value, list | tuple):
        return [_jsonable(v, f"{where}[{i}]") for i, v in enumerate(value)]
    if isinstance(value, dict):
        return {str(k): _jsonable(v, f"{where}[{k!r}]") for k, v in value.items()}
    if isinstance(value, Path):
        return str(value)
    if hasattr(value, "item") and getattr(value, "shape", None) == ():  # a numpy scalar
        return _jsonable(value.item(), where)
    raise TypeError(f"{where}: a {type(value).__name__} cannot be part of a sweep's config fingerprint; "
                    f"use dataclasses, dicts, lists, tuples, str, int, float, bool or None")


def config_fingerprint(config: Any) -> str:
    """SHA-256 (hex) of ``config``'s canonical JSON (dataclasses as dicts of their fields, tuples as lists)."""
    text = json.dumps(_jsonable(config), sort_keys=True, ensure_ascii=False, allow_nan=True)
    return hashlib.sha256(text.encode("utf-8")).hexdigest()


def atomic_write(path: Path, data: bytes) -> None:
    """Write ``data`` to ``path`` through a synced temporary file and a rename (all or nothing)."""
    tmp = path.with_name(f".{path.name}.{os.getpid()}.tmp")
    with open(tmp, "wb") as f:
        f.write(data)
        f.flush()
        os.fsync(f.fileno())
    os.replace(tmp, path)
    dir_fd = os.open(path.parent, os.O_RDONLY)
    try:
        os.fsync(dir_fd)
    finally:
        os.close(dir_fd)


def _differing_fields(old: Any, new: Any) -> list[str]:
    if isinstance(old, dict) and isinstance(new, dict):
        return sorted(k for k in set(old) | set(new) if old.get(k, _MISSING) != new.get(k, _MISSING))
    return ["(the whole config)"]


_MISSING = object()


class JobStore:
    """The finished jobs of one sweep, kept in the folder ``path``.

    ``config`` describes the sweep (a dataclass, or dicts and lists of plain values): everything that
    changes the jobs' results, and nothing that does not (workers, backend, progress bars), so that
    the same sweep run with other resources resumes from the same store. A folder made for another
    config is refused (:class:`StoreMismatchError`). One process at a time may hold a store open:
    use it as a context manager, or call :meth:`close`.

    Raises:
        StoreMismatchError: ``path`` holds a store made with another config (names the fields that differ).
        ValueError: ``path`` is a non-empty folder that is not a store, or a store of another format.
        BlockingIOError: another process has the store open.
    """

    def __init__(self, path: str | os.PathLike, *, config: Any) -> None:
        self.path = Path(path)
        self.config = _jsonable(config)
        self.fingerprint = config_fingerprint(config)
        self._lock_fd: int | None = None
        self._open()

    def _open(self) -> None:
        manifest = self.path / MANIFEST
        if manifest.exists():
            self._check_manifest(json.loads(manifest.read_text(encoding="utf-8")))
        elif self.path.exists() and (not self.path.is_dir() or any(self.path.iterdir())):
            raise ValueError(f"{self.path} is not a job store (no {MANIFEST}) and is not an empty folder; "
                             f"give a new folder or an existing store")
        (self.path / JOBS_DIR).mkdir(parents=True, exist_ok=True)
        (self.path / FAILED_DIR).mkdir(exist_ok=True)
        self._lock()
        if not manifest.exists():
            body = {"format": STORE_FORMAT, "fingerprint": self.fingerprint, "config": self.config}
            atomic_write(manifest, json.dumps(body, indent=1, sort_keys=True).encode("utf-8"))
        for stale in (*(self.path / JOBS_DIR).glob(".*.tmp"), *(self.path / FAILED_DIR).glob(".*.tmp")):
            stale.unlink()  # left by a process killed mid-write; the lock says none is writing now

    def _check_manifest(self, body: dict[str, Any]) -> None:
        if body.get("format") != STORE_FORMAT:
            raise ValueError(f"job store {self.path} has format {body.get('format')!r}, expected {STORE_FORMAT}")
        if body.get("fingerprint") != self.fingerprint:
            fields = ", ".join(_differing_fields(body.get("config"), self.config))
            raise StoreMismatchError(
                f"job store {self.path} was made for a different sweep (config fingerprint "
                f"{str(body.get('fingerprint'))[:12]}, this sweep's {self.fingerprint[:12]}; fields that differ: "
                f"{fields}); give another store folder, or delete this one to start the sweep anew")

    def _lock(self) -> None:
        fd = os.open(self.path / LOCK, os.O_RDWR | os.O_CREAT, 0o644)
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError as e:
            os.close(fd)
            raise BlockingIOError(f"job store {self.path} is open in another process") from e
        self._lock_fd = fd

    def close(self) -> None:
        """Release the store (its files stay)."""
        if self._lock_fd is not None:
            os.close(self._lock_fd)
            self._lock_fd = None

    def __enter__(self) -> JobStore:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def __del__(self) -> None:
        self.close()

    def _job_file(self, key: JobKey) -> Path:
        return self.path / JOBS_DIR / f"{key_filename(key)}.npz"

    def _failure_file(self, key: JobKey) -> Path:
        return self.path / FAILED_DIR / f"{key_filename(key)}.json"

    def __contains__(self, key: JobKey) -> bool:
        return self._job_file(key).exists()

    def __len__(self) -> int:
        return sum(1 for _ in (self.path / JOBS_DIR).glob("*.npz"))

    def get(self, key: JobKey) -> Any:
        """The stored result of ``key`` (KeyError when it has none)."""
        path = self._job_file(key)
        if not path.exists():
            raise KeyError(key)
        entry = codec.loads(path.read_bytes())
        if canonical_key(entry["key"]) != canonical_key(key):
            raise ValueError(f"{path} holds job {entry['key']!r}, not {key!r} (two keys with one hash)")
        return entry["result"]

    def put(self, key: JobKey, result: Any) -> None:
        """Store ``result`` as the finished job ``key`` (raises TypeError for a result it cannot store)."""
        data = codec.dumps({"key": key, "result": result}, where=f"result of job {key!r}")
        if self._lock_fd is None:
            raise ValueError(f"job store {self.path} is closed")
        atomic_write(self._job_file(key), data)
        self._failure_file(key).unlink(missing_ok=True)

    def keys(self) -> list[JobKey]:
        """The keys of the finished jobs, in file-name order."""
        return [codec.loads(p.read_bytes())["key"] for p in sorted((self.path / JOBS_DIR).glob("*.npz"))]

    def record_failure(self, key: JobKey, *, attempts: int, error: str) -> None:
        """Keep the last error of ``key``, which failed all its ``attempts``."""
        body = {"key": canonical_key(key), "attempts": attempts, "error": error}
        atomic_write(self._failure_file(key), json.dumps(body, indent=1).encode("utf-8"))

    def failures(self) -> dict[JobKey, str]:
        """Last error of each job that failed all its attempts and has not finished since."""
        out = {}
        for p in sorted((self.path / FAILED_DIR).glob("*.json")):
            body = json.loads(p.read_text(encoding="utf-8"))
            out[_key_from_canonical(body["key"])] = body["error"]
        return out
