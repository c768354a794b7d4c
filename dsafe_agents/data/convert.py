"""Copy a demonstration store into Zarr v2 or v3 (``dsafe convert``), checking every episode on the way.

A Zarr v2 copy is what zarr 2's API and diffusion_policy's
``ReplayBuffer.copy_from_path`` open: root group with groups ``data`` and
``meta``, time-first ``data/*`` arrays holding exactly ``meta/episode_ends[-1]``
rows, ``meta/episode_ends`` int64, Blosc-compressed chunks with '.'-separated
keys. The copy keeps the rows, dtypes, chunking and attributes; its format
version is the current one, so a version 1 store (no checksums) is upgraded:
its checksums are computed from the rows as read.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np

from dsafe_agents.data.integrity import (
    meta_crc32,
    mismatch,
    raise_if_bad,
    read_rows,
    recorded_checksums,
    stream_crc32,
    verify_data,
    verify_meta,
)
from dsafe_agents.data.layout import (
    CHECKSUM_COLUMNS,
    CHECKSUMS,
    DATA_ARRAYS,
    FORMAT_VERSION,
    META_ARRAYS,
    META_COLUMN,
    READABLE_VERSIONS,
    StoreError,
    episode_ranges,
    zarr_format_of,
)
from dsafe_agents.data.store import (
    build_atomically,
    check_layout,
    check_store,
    check_zarr_format,
    create_arrays,
    is_occupied,
    open_group,
)


def _copy(root, out, recorded: np.ndarray | None) -> np.ndarray:
    """Copy the committed rows and entries of ``root`` into the empty layout ``out``; returns the checksums.

    With ``recorded`` (a version 2 source), every episode is checked against it while it is copied.
    """
    ranges = episode_ranges(root)
    n = len(ranges)
    sums = np.zeros((n, len(CHECKSUM_COLUMNS)), dtype=np.uint32)
    meta = {name: read_rows(root, f"meta/{name}", 0, n) for name in META_ARRAYS}
    sums[:, CHECKSUM_COLUMNS.index(META_COLUMN)] = meta_crc32(meta)
    for name in DATA_ARRAYS:
        target = out[f"data/{name}"]
        sums[:, CHECKSUM_COLUMNS.index(name)] = stream_crc32(root, f"data/{name}", ranges,
                                                             sink=lambda rows, t=target: t.append(rows, axis=0))
    if recorded is not None:
        problems = [mismatch(root, col, np.flatnonzero(sums[:, k] != recorded[:, k]), ranges)
                    for k, col in enumerate(CHECKSUM_COLUMNS) if np.any(sums[:, k] != recorded[:, k])]
        raise_if_bad(root, problems)
    for name, values in meta.items():
        out[f"meta/{name}"].append(values)
    out[CHECKSUMS].append(sums, axis=0)
    return sums


def convert_store(src: str | Path, dst: str | Path, *, zarr_format: int) -> dict[str, Any]:
    """Write a copy of the store at ``src`` in Zarr format ``zarr_format`` (2 or 3) to the new path ``dst``.

    The copy is built beside ``dst`` and renamed into place once it has been
    read back and checked, so ``dst`` is either absent or complete. Returns a
    summary: ``episodes``, ``rows``, ``from_format``, ``to_format``, ``from_version``, ``to_version``.

    Raises:
        FileNotFoundError: nothing at ``src``.
        StoreError: ``src`` is not a readable store, or ``dst`` exists and is not an empty folder;
            StoreCorruptError: ``src`` fails its integrity record (nothing is written).
    """
    import zarr

    check_zarr_format(zarr_format)
    if zarr_format is None:
        raise ValueError("zarr_format must be 2 or 3, got None")
    src, dst = Path(src), Path(dst)
    root = open_group(src)
    check_layout(root, src, versions=READABLE_VERSIONS)
    version = root.attrs["format_version"]
    if is_occupied(dst) or dst.resolve() == src.resolve():
        raise StoreError(f"{dst} exists; refusing to write a converted store over it (give a new path)")
    recorded = None
    if version >= 2:
        verify_meta(root)
        recorded = recorded_checksums(root)
    chunks = {name: root[f"data/{name}"].chunks[0] for name in DATA_ARRAYS}

    def build(tmp: Path) -> None:
        out = zarr.open_group(str(tmp), mode="w", zarr_format=zarr_format)
        create_arrays(out, zarr_format, data_chunks=chunks)
        _copy(root, out, recorded)
        out.attrs.update({**dict(root.attrs), "format_version": FORMAT_VERSION})
        back = zarr.open_group(str(tmp), mode="r")
        check_store(back)
        verify_data(back, DATA_ARRAYS)

    build_atomically(dst, build)
    ends = root["meta/episode_ends"]
    return {"episodes": int(ends.shape[0]), "rows": int(ends[-1]) if ends.shape[0] else 0,
            "from_format": zarr_format_of(root), "to_format": zarr_format, "from_version": int(version),
            "to_version": FORMAT_VERSION}
