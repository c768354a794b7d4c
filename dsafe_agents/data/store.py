"""Demonstration datasets in Zarr v3, laid out as diffusion_policy's ``ReplayBuffer`` expects (Sec. II-G, III-C).

Layout of a store (a directory ``*.zarr``)::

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

All ``data/*`` arrays are time-first, chunked along time and compressed
(Blosc zstd). Root attributes: ``format`` (``"dsafe-demos"``),
``format_version``, ``env_id``, ``env_kwargs``, ``drivers`` (name and
parameters), ``collections`` (one entry per ``dsafe collect`` invocation
spec: drivers, base seed, curation, attempts so far).

Writing is episode by episode and crash-safe: an episode's rows are written
first and ``meta/episode_ends`` last, so a store interrupted mid-episode still
ends at its last finished episode; :meth:`DemoWriter.open` trims the leftover
rows before appending. A store is refused (nothing in it changed) when it is
not a dsafe store, has another format version, or another env config.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import numpy as np

FORMAT = "dsafe-demos"
FORMAT_VERSION = 1

#: name -> (dtype, per-row shape, rows per chunk)
DATA_ARRAYS: dict[str, tuple[str, tuple[int, ...], int]] = {
    "image": ("uint8", (96, 96, 3), 64),
    "state": ("float32", (5,), 4096),
    "action": ("float32", (2,), 4096),
    "sdf": ("float32", (), 4096),
    "on_road": ("bool", (), 4096),
    "collision": ("bool", (), 4096),
}
META_ARRAYS: dict[str, str] = {
    "episode_ends": "int64",
    "episode_seeds": "int64",
    "episode_driver": "int32",
    "episode_segment": "int32",
    "episode_lap_complete": "bool",
    "episode_collision_steps": "int32",
    "episode_off_road_steps": "int32",
}


class StoreError(ValueError):
    """A path that is not a usable dsafe demonstration store (wrong content, version or env config)."""


def _jsonable(obj: Any) -> Any:
    return json.loads(json.dumps(obj, default=lambda o: o.tolist() if hasattr(o, "tolist") else str(o)))


def _compressor():
    from zarr.codecs import BloscCodec

    return BloscCodec(cname="zstd", clevel=3, shuffle="bitshuffle")


def open_store(path: str | Path, mode: str = "r"):
    """Open a demonstration store and validate its layout and format version.

    Args:
        path: the ``.zarr`` directory.
        mode: ``"r"`` (read only) or ``"a"`` (read and write; see :class:`DemoWriter` for appending).

    Raises:
        FileNotFoundError: nothing at ``path``.
        StoreError: ``path`` holds something else, another format version or a broken layout.
    """
    import zarr

    if mode not in ("r", "a"):
        raise ValueError(f"mode must be 'r' or 'a', got {mode!r}")
    p = Path(path)
    if not p.exists():
        raise FileNotFoundError(f"no demonstration store at {p}")
    try:
        root = zarr.open_group(str(p), mode="r")
    except Exception as e:  # zarr raises several types for a non-store
        raise StoreError(
            f"{p} is not a Zarr group, so not a dsafe demonstration store ({type(e).__name__}: {e})"
        ) from e
    attrs = dict(root.attrs)
    if attrs.get("format") != FORMAT:
        raise StoreError(f"{p} is a Zarr group but not a dsafe demonstration store (format {attrs.get('format')!r}, "
                         f"expected {FORMAT!r})")
    if attrs.get("format_version") != FORMAT_VERSION:
        raise StoreError(f"{p} has format version {attrs.get('format_version')!r}; this code reads and writes "
                         f"version {FORMAT_VERSION}")
    for name in DATA_ARRAYS:
        if f"data/{name}" not in root:
            raise StoreError(f"{p} lacks data/{name}")
    for name in META_ARRAYS:
        if f"meta/{name}" not in root:
            raise StoreError(f"{p} lacks meta/{name}")
    ends = np.asarray(root["meta/episode_ends"][:], dtype=np.int64)
    if np.any(np.diff(ends) <= 0) or (len(ends) and ends[0] <= 0):
        raise StoreError(f"{p}: meta/episode_ends must be strictly increasing and positive")
    total = int(ends[-1]) if len(ends) else 0
    for name in DATA_ARRAYS:
        if root[f"data/{name}"].shape[0] < total:
            raise StoreError(f"{p}: data/{name} has {root[f'data/{name}'].shape[0]} rows, fewer than the "
                             f"{total} that meta/episode_ends ends at")
    return root if mode == "r" else zarr.open_group(str(p), mode="r+")


def episode_ranges(root) -> np.ndarray:
    """``(E, 2)`` ``[start, end)`` rows of each episode."""
    ends = np.asarray(root["meta/episode_ends"][:], dtype=np.int64)
    return np.stack([np.concatenate([[0], ends[:-1]]), ends], axis=1)


class DemoWriter:
    """Appends episodes to a store, one at a time, crash-safe (see the module docstring)."""

    def __init__(self, root) -> None:
        self.root = root
        self._trim()

    @classmethod
    def open(cls, path: str | Path, env_id: str, env_kwargs: dict | None = None) -> DemoWriter:
        """Create the store at ``path``, or open an existing one for appending.

        Raises:
            StoreError: ``path`` holds something else, another format version,
                or a store of another env id / env kwargs (nothing is changed).
        """
        import zarr

        p = Path(path)
        env_kwargs = _jsonable(env_kwargs or {})
        if p.exists() and (not p.is_dir() or any(p.iterdir())):
            root = open_store(p, mode="r")  # validates; raises on anything else
            have = (root.attrs.get("env_id"), root.attrs.get("env_kwargs"))
            if have != (env_id, env_kwargs):
                raise StoreError(f"{p} holds episodes of env {have[0]!r} with kwargs {have[1]!r}; refusing to append "
                                 f"episodes of {env_id!r} with kwargs {env_kwargs!r} (use another --out)")
            return cls(zarr.open_group(str(p), mode="r+"))
        root = zarr.open_group(str(p), mode="w")
        for name, (dtype, shape, chunk) in DATA_ARRAYS.items():
            root.create_array(f"data/{name}", shape=(0, *shape), chunks=(chunk, *shape), dtype=dtype,
                              compressors=_compressor())
        for name, dtype in META_ARRAYS.items():
            root.create_array(f"meta/{name}", shape=(0,), chunks=(1024,), dtype=dtype)
        root.attrs.update({
            "format": FORMAT,
            "format_version": FORMAT_VERSION,
            "env_id": env_id,
            "env_kwargs": env_kwargs,
            "drivers": [],
            "collections": [],
            "row_convention": "row t = (observation o_t, info returned with it, action a_t taken after observing o_t)",
        })
        return cls(root)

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
            arr = self.root[f"data/{name}"]
            if arr.shape[0] != total:
                arr.resize((total, *arr.shape[1:]))
        for name in META_ARRAYS:
            arr = self.root[f"meta/{name}"]
            if arr.shape[0] != n:
                arr.resize((n,))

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
        for name, (dtype, _, _) in DATA_ARRAYS.items():
            self.root[f"data/{name}"].append(np.asarray(data[name], dtype=dtype), axis=0)
        values = {
            "episode_seeds": episode.seed,
            "episode_driver": driver,
            "episode_segment": segment,
            "episode_lap_complete": episode.lap_complete,
            "episode_collision_steps": episode.collision_steps,
            "episode_off_road_steps": episode.off_road_steps,
        }
        for name, v in values.items():
            self.root[f"meta/{name}"].append(np.array([v], dtype=META_ARRAYS[name]))
        # the commit point: only now does the episode exist for readers
        self.root["meta/episode_ends"].append(np.array([self.n_steps + t], dtype=np.int64))
