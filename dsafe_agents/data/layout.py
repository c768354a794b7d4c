"""The demonstration store's layout: array names, dtypes, chunking, format version, errors (``docs/datasets.md``).

Shared by :mod:`~dsafe_agents.data.store` (reading and appending),
:mod:`~dsafe_agents.data.integrity` (checksums) and
:mod:`~dsafe_agents.data.convert` (Zarr v2 / v3 copies).
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

FORMAT = "dsafe-demos"
#: 2: version 1 plus ``meta/episode_checksums`` (the integrity record of every episode)
FORMAT_VERSION = 2
#: the versions :func:`~dsafe_agents.data.convert.convert_store` reads (1 has no checksums)
READABLE_VERSIONS = (1, 2)

#: name -> (dtype, per-row shape, rows per chunk)
DATA_ARRAYS: dict[str, tuple[str, tuple[int, ...], int]] = {
    "image": ("uint8", (96, 96, 3), 64),
    "state": ("float32", (5,), 4096),
    "action": ("float32", (2,), 4096),
    "sdf": ("float32", (), 4096),
    "on_road": ("bool", (), 4096),
    "collision": ("bool", (), 4096),
}
#: name -> dtype; every meta array is 1-D, one entry per episode
META_ARRAYS: dict[str, str] = {
    "episode_ends": "int64",
    "episode_seeds": "int64",
    "episode_driver": "int32",
    "episode_segment": "int32",
    "episode_lap_complete": "bool",
    "episode_collision_steps": "int32",
    "episode_off_road_steps": "int32",
}
META_CHUNK = 1024  # episodes per chunk of a meta array

#: ``(E, len(CHECKSUM_COLUMNS))`` uint32: crc32 of each episode's rows of each data array, and of its meta entries
CHECKSUMS = "meta/episode_checksums"
CHECKSUM_ALGORITHM = "crc32"
META_COLUMN = "meta"  # the column of an episode's entries of every META_ARRAYS array
CHECKSUM_COLUMNS: tuple[str, ...] = (*DATA_ARRAYS, META_COLUMN)

ZARR_FORMATS = (2, 3)
DEFAULT_ZARR_FORMAT = 3


class StoreError(ValueError):
    """A path that is not a usable dsafe demonstration store (wrong content, version or env config)."""


class StoreCorruptError(StoreError):
    """A store whose stored rows fail their integrity record: a missing, truncated or altered chunk file.

    The message names the store, the array, the episode(s) and, where one is found, the chunk file.
    """


def episode_ranges(root) -> np.ndarray:
    """``(E, 2)`` ``[start, end)`` rows of each episode."""
    ends = np.asarray(root["meta/episode_ends"][:], dtype=np.int64)
    return np.stack([np.concatenate([[0], ends[:-1]]), ends], axis=1)


def store_path(root) -> Path:
    """The directory of the (local) store ``root`` lives in."""
    return Path(getattr(root.store, "root", str(root.store)))


def zarr_format_of(root) -> int:
    """2 or 3: the Zarr format the group ``root`` is stored in."""
    return int(root.metadata.zarr_format)
