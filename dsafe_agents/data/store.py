"""Demonstration datasets in Zarr (v3, or v2 for diffusion_policy), in diffusion_policy's ``ReplayBuffer`` layout.

Layout of a store (a directory ``*.zarr``; the manual is ``docs/datasets.md``)::

    data/image      uint8   (T, 96, 96, 3)   ego-centric patch o_t
    data/state      float32 (T, 5)           [x, y, theta, vx, vy]
    data/action     float32 (T, 2)           [a_s, a_v] taken after observing row t
    data/sdf        float32 (T,)             certificate V at the car (info of row t)
    data/on_road    bool    (T,)
    data/collision  bool    (T,)             the step that led to row t touched an obstacle
    meta/episode_ends           int64 (E,)   exclusive end row of each episode (diffusion_policy)
    meta/episode_seeds          int64 (E,)   env / driver seed of each episode
    meta/episode_driver         int32 (E,)   index into the ``drivers`` attribute
    meta/episode_segment        int32 (E,)   index into the ``collections`` attribute
    meta/episode_lap_complete   bool  (E,)
    meta/episode_collision_steps int32 (E,)  collision steps (all steps, the last included)
    meta/episode_off_road_steps  int32 (E,)
    meta/episode_checksums      uint32 (E, 7) crc32 of each episode's rows of each data array, and of its meta
                                              entries (columns in the array's ``columns`` attribute)

All ``data/*`` arrays are time-first, chunked along time and compressed
(Blosc zstd). Root attributes: ``format`` (``"dsafe-demos"``),
``format_version``, ``env_id``, ``env_kwargs``, ``drivers`` (name and
parameters), ``collections`` (one entry per ``dsafe collect`` invocation
spec: drivers, base seed, curation, attempts so far).

Writing is episode by episode and crash-safe: an episode's rows are written
first, then its meta entries and checksums, and ``meta/episode_ends`` last, so
a store interrupted mid-episode still ends at its last finished episode;
:meth:`DemoWriter.open` trims the leftover rows before appending. A store is
refused (nothing in it changed) when it is not a dsafe store, has another
format version, or another env config. :func:`open_store` checks every
episode against its checksums (see :mod:`~dsafe_agents.data.integrity`).
"""

from __future__ import annotations

import json
import os
import uuid
from collections.abc import Collection
from pathlib import Path
from typing import Any

import numpy as np

from dsafe_agents.data.integrity import episode_record, read_rows, verify_data, verify_meta
from dsafe_agents.data.layout import (
    CHECKSUM_ALGORITHM,
    CHECKSUM_COLUMNS,
    CHECKSUMS,
    DATA_ARRAYS,
    DEFAULT_ZARR_FORMAT,
    FORMAT,
    FORMAT_VERSION,
    META_ARRAYS,
    META_CHUNK,
    ZARR_FORMATS,
    StoreCorruptError,
    StoreError,
    episode_ranges,
    store_path,
    zarr_format_of,
)

__all__ = [
    "DATA_ARRAYS",
    "FORMAT",
    "FORMAT_VERSION",
    "META_ARRAYS",
    "DemoWriter",
    "StoreCorruptError",
    "StoreError",
    "check_store",
    "episode_ranges",
    "open_store",
]


def _jsonable(obj: Any) -> Any:
    return json.loads(json.dumps(obj, default=lambda o: o.tolist() if hasattr(o, "tolist") else str(o)))


def _blosc_v3():
    from zarr.codecs import BloscCodec

    return BloscCodec(cname="zstd", clevel=3, shuffle="bitshuffle")


def _blosc_v2():
    from numcodecs import Blosc

    return Blosc(cname="zstd", clevel=3, shuffle=Blosc.BITSHUFFLE)


#: Zarr format -> compressor of the ``data/*`` arrays (the same Blosc zstd + bitshuffle, in each format's codec API)
DATA_COMPRESSORS = {3: _blosc_v3, 2: _blosc_v2}


def open_group(p: Path):
    """The Zarr group (v2 or v3) at ``p``, read only; FileNotFoundError or StoreError if there is none."""
    import zarr

    if not p.exists():
        raise FileNotFoundError(f"no demonstration store at {p}")
    try:
        return zarr.open_group(str(p), mode="r")
    except Exception as e:  # zarr raises several types for a non-store
        raise StoreError(
            f"{p} is not a Zarr group, so not a dsafe demonstration store ({type(e).__name__}: {e})"
        ) from e


def check_layout(root, p: Path, versions: Collection[int] = (FORMAT_VERSION,)) -> None:
    """Check the format, version, arrays and row counts of the store ``root`` at ``p`` (reads only meta data).

    Raises:
        StoreError: another format, a version not in ``versions`` or a broken layout.
    """
    attrs = dict(root.attrs)
    if attrs.get("format") != FORMAT:
        raise StoreError(f"{p} is a Zarr group but not a dsafe demonstration store (format {attrs.get('format')!r}, "
                         f"expected {FORMAT!r})")
    version = attrs.get("format_version")
    if version not in versions:
        hint = (f"; version 1 stores have no integrity checksums: `dsafe convert --zarr-format 3 {p} NEW.zarr` "
                f"copies one into version {FORMAT_VERSION}" if version == 1 else "")
        raise StoreError(f"{p} has format version {version!r}; this code reads version "
                         f"{' or '.join(map(str, versions))}{hint}")
    paths = [f"data/{n}" for n in DATA_ARRAYS] + [f"meta/{n}" for n in META_ARRAYS]
    paths += [CHECKSUMS] if version >= 2 else []
    for path in paths:
        if path not in root:
            raise StoreError(f"{p} lacks {path}")
    ends = read_rows(root, "meta/episode_ends", 0, root["meta/episode_ends"].shape[0]).astype(np.int64)
    if np.any(np.diff(ends) <= 0) or (len(ends) and ends[0] <= 0):
        raise StoreError(f"{p}: meta/episode_ends must be strictly increasing and positive")
    total = int(ends[-1]) if len(ends) else 0
    for name in DATA_ARRAYS:
        if root[f"data/{name}"].shape[0] < total:
            raise StoreError(f"{p}: data/{name} has {root[f'data/{name}'].shape[0]} rows, fewer than the "
                             f"{total} that meta/episode_ends ends at")
    for path in paths:
        if path.startswith("meta/") and root[path].shape[0] < len(ends):
            raise StoreError(f"{p}: {path} has {root[path].shape[0]} entries, fewer than the {len(ends)} episodes")
    if version >= 2 and tuple(root[CHECKSUMS].attrs.get("columns", ())) != CHECKSUM_COLUMNS:
        raise StoreError(f"{p}: {CHECKSUMS} has columns {root[CHECKSUMS].attrs.get('columns')!r}, "
                         f"expected {list(CHECKSUM_COLUMNS)}")


def _verified_names(verify: bool | Collection[str]) -> tuple[str, ...]:
    if isinstance(verify, bool):
        return tuple(DATA_ARRAYS) if verify else ()
    names = tuple(verify)
    unknown = [n for n in names if n not in DATA_ARRAYS]
    if unknown or isinstance(verify, str):
        raise ValueError(f"verify must be a bool or a collection of data array names {list(DATA_ARRAYS)}, "
                         f"got {verify!r}")
    return names


def check_store(root) -> None:
    """Check an opened store's layout, format version and every episode's meta entries (not its rows).

    Raises:
        StoreError: as :func:`open_store`; StoreCorruptError: an episode's meta entries fail their checksum.
    """
    check_layout(root, store_path(root))
    verify_meta(root)


def open_store(path: str | Path, mode: str = "r", *, verify: bool | Collection[str] = True):
    """Open a demonstration store (Zarr v2 or v3) and check its layout, format version and integrity.

    Every episode's meta entries are checked against its checksums; so are its
    rows of the data arrays named by ``verify`` (``True``: all, reading and
    decoding the whole store once, mostly its images; ``False``: none). Reads
    after this are plain zarr reads of the checked rows.

    Args:
        path: the ``.zarr`` directory.
        mode: ``"r"`` (read only) or ``"a"`` (read and write; see :class:`DemoWriter` for appending).
        verify: which ``data/*`` arrays to check row by row now (bool or names).

    Raises:
        FileNotFoundError: nothing at ``path``.
        StoreError: ``path`` holds something else, another format version or a broken layout.
        StoreCorruptError: a missing or damaged chunk (names the store, the array, the episodes, the file).
    """
    import zarr

    if mode not in ("r", "a"):
        raise ValueError(f"mode must be 'r' or 'a', got {mode!r}")
    names = _verified_names(verify)
    p = Path(path)
    root = open_group(p)
    check_store(root)
    verify_data(root, names)
    return root if mode == "r" else zarr.open_group(str(p), mode="r+")


def create_arrays(root, zarr_format: int, data_chunks: dict[str, int] | None = None) -> None:
    """Create the empty arrays of the layout in the new group ``root`` (``data_chunks``: rows per chunk by name,
    default :data:`DATA_ARRAYS`')."""
    compressor = DATA_COMPRESSORS[zarr_format]
    for name, (dtype, shape, chunk) in DATA_ARRAYS.items():
        rows = (data_chunks or {}).get(name, chunk)
        root.create_array(f"data/{name}", shape=(0, *shape), chunks=(rows, *shape), dtype=dtype,
                          compressors=compressor())
    for name, dtype in META_ARRAYS.items():
        root.create_array(f"meta/{name}", shape=(0,), chunks=(META_CHUNK,), dtype=dtype)
    sums = root.create_array(CHECKSUMS, shape=(0, len(CHECKSUM_COLUMNS)), chunks=(META_CHUNK, len(CHECKSUM_COLUMNS)),
                             dtype="uint32")
    sums.attrs.update({"algorithm": CHECKSUM_ALGORITHM, "columns": list(CHECKSUM_COLUMNS),
                       "covers": "the C-order bytes of the episode's rows of each data array in its dtype; "
                                 "'meta': its entries of every meta array but this one, in layout order"})


def build_atomically(p: Path, build) -> None:
    """Run ``build(path)`` on a fresh sibling of ``p`` and rename it to ``p`` (absent or an empty folder)."""
    import shutil

    p.parent.mkdir(parents=True, exist_ok=True)
    tmp = p.parent / f".{p.name}.{uuid.uuid4().hex}.partial"
    try:
        build(tmp)
        os.replace(tmp, p)
    finally:
        if tmp.exists():
            shutil.rmtree(tmp)


def check_zarr_format(zarr_format: int | None) -> None:
    """ValueError unless ``zarr_format`` is one of :data:`ZARR_FORMATS` or None."""
    if zarr_format is not None and (isinstance(zarr_format, bool) or zarr_format not in ZARR_FORMATS):
        raise ValueError(f"zarr_format must be one of {ZARR_FORMATS} (or None), got {zarr_format!r}")


def _trim_array(arr, n: int) -> None:
    """Shrink ``arr`` to ``n`` rows, leaving its last chunk's bytes those of an array that never held more.

    The dropped rows that share the last kept chunk are first set to the fill
    value: a resumed collection then writes the same chunk files as an
    uninterrupted one. Each step leaves the array valid if the process dies.
    """
    if arr.shape[0] == n:
        return
    chunk = arr.chunks[0]
    edge = -(-n // chunk) * chunk  # end of the chunk that holds row n - 1
    rest = arr.shape[1:]
    if edge > n:
        arr.resize((edge, *rest))
        arr[n:edge] = arr.fill_value
    arr.resize((n, *rest))


def is_occupied(p: Path) -> bool:
    """``p`` exists and is a file or a non-empty folder (where a new store may not be built)."""
    return p.exists() and (not p.is_dir() or any(p.iterdir()))


class DemoWriter:
    """Appends episodes to a store, one at a time, crash-safe (see the module docstring)."""

    def __init__(self, root) -> None:
        self.root = root
        self._trim()

    @classmethod
    def open(cls, path: str | Path, env_id: str, env_kwargs: dict | None = None, *,
             zarr_format: int | None = None) -> DemoWriter:
        """Create the store at ``path``, or open an existing one (checked in full, see :func:`open_store`) to append.

        ``zarr_format`` (2 or 3) is the format of a new store (default 3); an
        existing store keeps its own, and naming another one is refused.

        Raises:
            StoreError: ``path`` holds something else, another format version, a store of another env id /
                env kwargs or another Zarr format (nothing is changed); StoreCorruptError: a damaged store.
        """
        import zarr

        check_zarr_format(zarr_format)
        p = Path(path)
        env_kwargs = _jsonable(env_kwargs or {})
        if is_occupied(p):
            root = open_store(p, mode="r")  # validates; raises on anything else
            have = (root.attrs.get("env_id"), root.attrs.get("env_kwargs"))
            if have != (env_id, env_kwargs):
                raise StoreError(f"{p} holds episodes of env {have[0]!r} with kwargs {have[1]!r}; refusing to append "
                                 f"episodes of {env_id!r} with kwargs {env_kwargs!r} (use another --out)")
            if zarr_format is not None and zarr_format != zarr_format_of(root):
                raise StoreError(f"{p} is a Zarr v{zarr_format_of(root)} store; refusing to append to it as Zarr "
                                 f"v{zarr_format} (leave the format out, or use another --out)")
            return cls(zarr.open_group(str(p), mode="r+"))
        fmt = DEFAULT_ZARR_FORMAT if zarr_format is None else zarr_format

        def build(tmp: Path) -> None:
            root = zarr.open_group(str(tmp), mode="w", zarr_format=fmt)
            create_arrays(root, fmt)
            root.attrs.update({
                "format": FORMAT,
                "format_version": FORMAT_VERSION,
                "env_id": env_id,
                "env_kwargs": env_kwargs,
                "drivers": [],
                "collections": [],
                "row_convention": "row t = (observation o_t, info returned with it, action a_t taken after "
                                  "observing o_t)",
            })

        build_atomically(p, build)
        return cls(zarr.open_group(str(p), mode="r+"))

    @property
    def n_episodes(self) -> int:
        return int(self.root["meta/episode_ends"].shape[0])

    @property
    def n_steps(self) -> int:
        ends = self.root["meta/episode_ends"]
        return int(ends[-1]) if ends.shape[0] else 0

    def _trim(self) -> None:
        """Drop rows and meta entries beyond the last committed episode (an interrupted write)."""
        total, n = self.n_steps, self.n_episodes
        for name in DATA_ARRAYS:
            _trim_array(self.root[f"data/{name}"], total)
        for path in [f"meta/{name}" for name in META_ARRAYS] + [CHECKSUMS]:
            _trim_array(self.root[path], n)

    def driver_index(self, name: str, params: dict) -> int:
        """Index of ``(name, params)`` in the ``drivers`` attribute, added if new."""
        entry = {"name": name, "params": _jsonable(params)}
        drivers = list(self.root.attrs.get("drivers", []))
        if entry not in drivers:
            drivers.append(entry)
            self.root.attrs["drivers"] = drivers
        return drivers.index(entry)

    def collection_index(self, spec: dict) -> int:
        """Index of the collection ``spec`` (drivers, seed, curation) in ``collections``, added if new."""
        spec = _jsonable(spec)
        cols = list(self.root.attrs.get("collections", []))
        for i, c in enumerate(cols):
            if c["spec"] == spec:
                return i
        cols.append({"spec": spec, "attempts": 0})
        self.root.attrs["collections"] = cols
        return len(cols) - 1

    def attempts(self, segment: int) -> int:
        """Episodes tried (kept or dropped) by collection ``segment`` so far."""
        return int(self.root.attrs["collections"][segment]["attempts"])

    def set_attempts(self, segment: int, attempts: int) -> None:
        cols = list(self.root.attrs["collections"])
        cols[segment] = {**cols[segment], "attempts": int(attempts)}
        self.root.attrs["collections"] = cols

    def segment_episodes(self, segment: int) -> int:
        return int(np.sum(self.root["meta/episode_segment"][:] == segment))

    def append(self, episode, driver: int, segment: int) -> None:
        """Append one recorded :class:`~dsafe_agents.data.rollout.Episode` (``record=True``).

        ``driver`` and ``segment`` come from :meth:`driver_index` and :meth:`collection_index`.
        """
        n_drivers, n_cols = len(self.root.attrs["drivers"]), len(self.root.attrs["collections"])
        if not 0 <= driver < n_drivers or not 0 <= segment < n_cols:
            raise ValueError(f"driver {driver} / segment {segment} not registered (the store has {n_drivers} "
                             f"drivers and {n_cols} collections): use driver_index() and collection_index()")
        data = episode.data
        t = len(data.get("action", ()))
        if t == 0:
            raise ValueError(f"episode of seed {episode.seed} has no recorded rows (run it with record=True)")
        for name, (_dtype, shape, _) in DATA_ARRAYS.items():
            if name not in data or data[name].shape != (t, *shape):
                got = None if name not in data else data[name].shape
                raise ValueError(f"episode data[{name!r}] must have shape {(t, *shape)}, got {got}")
        rows = {name: np.asarray(data[name], dtype=dtype) for name, (dtype, _, _) in DATA_ARRAYS.items()}
        end = self.n_steps + t
        values = {
            "episode_ends": end,
            "episode_seeds": episode.seed,
            "episode_driver": driver,
            "episode_segment": segment,
            "episode_lap_complete": episode.lap_complete,
            "episode_collision_steps": episode.collision_steps,
            "episode_off_road_steps": episode.off_road_steps,
        }
        record = episode_record(rows, values)
        for name, r in rows.items():
            self.root[f"data/{name}"].append(r, axis=0)
        for name, v in values.items():
            if name != "episode_ends":
                self.root[f"meta/{name}"].append(np.array([v], dtype=META_ARRAYS[name]))
        self.root[CHECKSUMS].append(record[None], axis=0)
        # the commit point: only now does the episode exist for readers
        self.root["meta/episode_ends"].append(np.array([end], dtype=np.int64))
