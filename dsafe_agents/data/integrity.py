"""Integrity of a demonstration store: per-episode checksums, written with each episode and checked on reading.

Each episode's record is one row of ``meta/episode_checksums`` (uint32,
columns :data:`~dsafe_agents.data.layout.CHECKSUM_COLUMNS`): the crc32 of the
C-order bytes of the episode's rows of every ``data/*`` array in its stored
dtype, and the crc32 of its entries of every ``meta/*`` array (in
:data:`~dsafe_agents.data.layout.META_ARRAYS` order, ``episode_ends``
included). The rows an episode owns are ``meta/episode_ends``' ``[start, end)``,
the same for every array since they are all time-first.

A deleted chunk file reads as the fill value (zeros), and an altered one may
decode to other values: both fail the checksum. A truncated or garbage chunk
fails to decode; :func:`read_rows` then names its file. Either way a
:class:`~dsafe_agents.data.layout.StoreCorruptError` names the store, the array
and the episodes.
"""

from __future__ import annotations

import zlib
from collections.abc import Callable, Iterable, Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np

from dsafe_agents.data.layout import (
    CHECKSUM_COLUMNS,
    CHECKSUMS,
    DATA_ARRAYS,
    META_ARRAYS,
    META_COLUMN,
    StoreCorruptError,
    episode_ranges,
    store_path,
)

BLOCK_BYTES = 32 * 2**20  # decoded bytes read at a time when streaming an array through its checksums
MAX_LISTED = 8  # episodes or chunk files named in one message


def rows_crc32(values: np.ndarray, crc: int = 0) -> int:
    """crc32 of the C-order bytes of ``values`` (continuing from ``crc``)."""
    return zlib.crc32(np.ascontiguousarray(values), crc)


def meta_crc32(meta: Mapping[str, np.ndarray]) -> np.ndarray:
    """``(E,)`` uint32: crc32 of each episode's entries of the meta arrays (``name -> (E,)`` values)."""
    cols = [np.ascontiguousarray(np.asarray(meta[name], dtype=dtype)) for name, dtype in META_ARRAYS.items()]
    n = len(cols[0])
    if n == 0:
        return np.zeros(0, dtype=np.uint32)
    rows = np.concatenate([c.view(np.uint8).reshape(n, -1) for c in cols], axis=1)
    return np.array([zlib.crc32(r) for r in rows], dtype=np.uint32)


def episode_record(data: Mapping[str, np.ndarray], meta: Mapping[str, Any]) -> np.ndarray:
    """``(len(CHECKSUM_COLUMNS),)`` uint32: the checksums of one episode, its rows ``data`` in the stored dtypes
    and its scalar ``meta`` entries."""
    record = [rows_crc32(np.asarray(data[name], dtype=dtype)) for name, (dtype, _, _) in DATA_ARRAYS.items()]
    record.append(int(meta_crc32({k: np.array([v]) for k, v in meta.items()})[0]))
    return np.array(record, dtype=np.uint32)


def chunk_file(root, path: str, row_chunk: int) -> Path:
    """The file of chunk ``row_chunk`` (along time) of the array at ``path`` (either Zarr format)."""
    arr = root[path]
    key = arr.metadata.encode_chunk_key((row_chunk,) + (0,) * (arr.ndim - 1))
    return store_path(root) / path / key


def _episodes_of_rows(root, path: str, start: int, stop: int) -> str:
    """'episodes i..j' owning rows ``[start, stop)`` of ``path``."""
    if not path.startswith("data/"):
        lo, hi = start, stop - 1
    else:
        try:
            ends = np.asarray(root["meta/episode_ends"][:], dtype=np.int64)
        except Exception:  # episode_ends itself unreadable: rows are all we can name
            return f"rows {start}..{stop - 1}"
        lo, hi = int(np.searchsorted(ends, start, side="right")), int(np.searchsorted(ends, stop - 1, side="right"))
        if lo >= len(ends):
            return f"rows {start}..{stop - 1}, after the last committed episode"
        hi = min(hi, len(ends) - 1)
    return f"episode {lo}" if lo == hi else f"episodes {lo}..{hi}"


def read_rows(root, path: str, start: int, stop: int, *, array=None) -> np.ndarray:
    """Rows ``[start, stop)`` of the array at ``path``; a chunk that does not decode is named in the error.

    ``array``: ``root[path]`` if already opened (saves reading its metadata again).

    Raises:
        StoreCorruptError: a chunk file of those rows is truncated or not what its codec wrote.
    """
    arr = root[path] if array is None else array
    try:
        return np.asarray(arr[start:stop])
    except Exception as err:  # codecs raise RuntimeError, ValueError, ...: find the chunk that fails
        chunk = arr.chunks[0]
        for i in range(start // chunk, (stop - 1) // chunk + 1):
            a, b = i * chunk, min((i + 1) * chunk, arr.shape[0])
            try:
                arr[a:b]
            except Exception as e:
                raise StoreCorruptError(
                    f"{store_path(root)}: chunk file {chunk_file(root, path, i)} of {path} cannot be decoded "
                    f"({type(e).__name__}: {e}); it holds rows {a}..{b - 1} ({_episodes_of_rows(root, path, a, b)})"
                ) from e
        raise err


def _blocks(root, path: str, start: int, stop: int):
    """``(a, b, rows a..b-1)`` over ``[start, stop)`` in reads of whole chunks, about :data:`BLOCK_BYTES` each."""
    arr = root[path]
    row_bytes = arr.dtype.itemsize * int(np.prod(arr.shape[1:], dtype=np.int64))
    block = arr.chunks[0] * max(1, BLOCK_BYTES // max(1, row_bytes * arr.chunks[0]))
    a = start
    while a < stop:
        b = min(stop, (a // block + 1) * block)
        yield a, b, read_rows(root, path, a, b, array=arr)
        a = b


def stream_crc32(root, path: str, ranges: np.ndarray, sink: Callable[[np.ndarray], Any] | None = None) -> np.ndarray:
    """crc32 of rows ``[start, end)`` of ``path`` for each row of ``ranges`` (sorted, disjoint), read in blocks.

    ``sink``, if given, is called with every block read, in row order (a copy writes them on).
    """
    out = np.zeros(len(ranges), dtype=np.uint32)
    i = 0
    while i < len(ranges):
        j = i  # a run of adjacent ranges is read in one pass
        while j + 1 < len(ranges) and ranges[j + 1, 0] == ranges[j, 1]:
            j += 1
        k, crc = i, 0
        for a, b, rows in _blocks(root, path, int(ranges[i, 0]), int(ranges[j, 1])):
            if sink is not None:
                sink(rows)
            while k <= j:
                s, e = int(ranges[k, 0]), int(ranges[k, 1])
                crc = rows_crc32(rows[max(s, a) - a: min(e, b) - a], crc)
                if e > b:
                    break
                out[k], crc, k = crc, 0, k + 1
        i = j + 1
    return out


def recorded_checksums(root) -> np.ndarray:
    """``(E, len(CHECKSUM_COLUMNS))`` uint32: the integrity record of the committed episodes."""
    n = int(root["meta/episode_ends"].shape[0])
    return read_rows(root, CHECKSUMS, 0, n).astype(np.uint32, copy=False)


def _absent_chunks(root, path: str, ranges: np.ndarray) -> list[Path]:
    chunk = root[path].chunks[0]
    files = []
    for s, e in ranges:
        for i in range(int(s) // chunk, (int(e) - 1) // chunk + 1):
            f = chunk_file(root, path, i)
            if f not in files and not f.exists():
                files.append(f)
    return files


def _listed(items: Sequence) -> str:
    head = ", ".join(str(x) for x in items[:MAX_LISTED])
    return head + (f" and {len(items) - MAX_LISTED} more" if len(items) > MAX_LISTED else "")


def mismatch(root, column: str, bad: np.ndarray, ranges: np.ndarray) -> str:
    """One array's part of a :class:`StoreCorruptError` message: the failing episodes and any absent chunk files."""
    path = f"data/{column}" if column != META_COLUMN else "meta/*"
    first = int(bad[0])
    where = f"rows {ranges[first, 0]}..{ranges[first, 1] - 1}" if column != META_COLUMN else "its entries"
    msg = (f"{path} of episode{'s' if len(bad) > 1 else ''} {_listed([int(e) for e in bad])} fails its "
           f"crc32 checksum (episode {first}: {where})")
    per_episode = np.stack([bad, bad + 1], axis=1)
    if column == META_COLUMN:
        owners, rows = [f"meta/{m}" for m in META_ARRAYS], per_episode
    else:
        owners, rows = [path], ranges[bad]
    absent = [f for owner in owners for f in _absent_chunks(root, owner, rows)]
    absent += _absent_chunks(root, CHECKSUMS, per_episode)
    if absent:
        msg += f"; chunk file{'s' if len(absent) > 1 else ''} {_listed(absent)} missing (read as zeros)"
    return msg


def raise_if_bad(root, problems: list[str]) -> None:
    if problems:
        raise StoreCorruptError(f"{store_path(root)}: " + "; ".join(problems)
                                + ". The store is damaged: restore it from a copy or collect those episodes again")


def _selection(root, episodes: Iterable[int] | None) -> tuple[np.ndarray, np.ndarray]:
    ranges = episode_ranges(root)
    sel = np.arange(len(ranges)) if episodes is None else np.unique(np.asarray(list(episodes), dtype=np.int64))
    return ranges, sel


def verify_meta(root) -> None:
    """Check every committed episode's meta entries against its record (cheap: E entries per array).

    Raises:
        StoreCorruptError: an episode's meta entries differ from those recorded.
    """
    n = int(root["meta/episode_ends"].shape[0])
    if n == 0:
        return
    got = meta_crc32({name: read_rows(root, f"meta/{name}", 0, n) for name in META_ARRAYS})
    recorded = recorded_checksums(root)[:, CHECKSUM_COLUMNS.index(META_COLUMN)]
    bad = np.flatnonzero(got != recorded)
    raise_if_bad(root, [mismatch(root, META_COLUMN, bad, episode_ranges(root))] if len(bad) else [])


def verify_data(root, names: Iterable[str], episodes: Iterable[int] | None = None) -> None:
    """Read the rows of ``episodes`` (default all) of each ``data/<name>`` once and check them against the record.

    Raises:
        StoreCorruptError: names the store, each failing array with its episodes, and any missing chunk files;
            or the chunk file that does not decode.
    """
    ranges, sel = _selection(root, episodes)
    if len(sel) == 0:
        return
    recorded = recorded_checksums(root)
    problems = []
    for name in names:
        got = stream_crc32(root, f"data/{name}", ranges[sel])
        bad = sel[got != recorded[sel, CHECKSUM_COLUMNS.index(name)]]
        if len(bad):
            problems.append(mismatch(root, name, bad, ranges))
    raise_if_bad(root, problems)


def check_rows(root, name: str, values: np.ndarray, episodes: Iterable[int] | None = None) -> None:
    """Check rows already read (``values`` = rows ``0..`` of ``data/<name>``) of ``episodes`` against the record.

    Raises:
        StoreCorruptError: as :func:`verify_data`.
    """
    ranges, sel = _selection(root, episodes)
    recorded = recorded_checksums(root)[:, CHECKSUM_COLUMNS.index(name)]
    got = np.array([rows_crc32(values[s:e]) for s, e in ranges[sel]], dtype=np.uint32)
    bad = sel[got != recorded[sel]]
    raise_if_bad(root, [mismatch(root, name, bad, ranges)] if len(bad) else [])
