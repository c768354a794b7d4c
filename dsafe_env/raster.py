"""Rasterising track polygons onto the certificate's grid (vectorised numpy).

The grid convention is the certificate's: sample ``[j, i]`` sits at world
``(origin[0] + i * resolution, origin[1] + j * resolution)``.
"""

from __future__ import annotations

import numpy as np

# Work on at most this many candidate cells at once (memory bound, ~50 MB).
_MAX_CELLS_PER_CHUNK = 2_000_000
_TRIANGLES_PER_CHUNK = 64


def cell_centres(origin: tuple[float, float], resolution: float, shape: tuple[int, int]):
    """World x (per column) and y (per row) of the sample points of a grid."""
    h, w = shape
    xs = origin[0] + resolution * np.arange(w)
    ys = origin[1] + resolution * np.arange(h)
    return xs, ys


def fill_triangles(
    mask: np.ndarray, triangles: np.ndarray, origin: tuple[float, float], resolution: float
) -> None:
    """Set to True every cell of ``mask`` whose sample point lies in a triangle.

    ``triangles`` is ``(T, 3, 2)`` in world units, either orientation;
    degenerate (zero-area) triangles are skipped. Works triangle-batched: each
    triangle tests only the cells of its own bounding box.
    """
    tri = np.asarray(triangles, dtype=np.float64).reshape(-1, 3, 2)
    a, b, c = tri[:, 0], tri[:, 1], tri[:, 2]
    area2 = (b[:, 0] - a[:, 0]) * (c[:, 1] - a[:, 1]) - (b[:, 1] - a[:, 1]) * (c[:, 0] - a[:, 0])
    tri = tri[np.abs(area2) > 1e-12]
    if len(tri) == 0:
        return
    h, w = mask.shape
    o = np.asarray(origin, dtype=np.float64)
    lo = np.floor((tri.min(axis=1) - o) / resolution).astype(np.int64)
    hi = np.ceil((tri.max(axis=1) - o) / resolution).astype(np.int64)
    lo = np.clip(lo, 0, [w - 1, h - 1])
    hi = np.clip(hi, 0, [w - 1, h - 1])
    size = hi - lo + 1
    # Triangles of similar bounding-box shape go together, so that padding
    # every box of a chunk to the chunk's largest wastes little work.
    order = np.lexsort((size[:, 1], size[:, 0]))
    chunk = max(1, min(_TRIANGLES_PER_CHUNK, _MAX_CELLS_PER_CHUNK // int(size.prod(axis=1).max())))
    # edge tests relative to each box's first cell, in float32 (exact enough
    # for a cell-centre test, half the memory traffic of float64)
    for start in range(0, len(order), chunk):
        idx = order[start:start + chunk]
        bw, bh = size[idx].max(axis=0)
        base = o + lo[idx] * resolution  # world position of each box's first cell
        t = (tri[idx] - base[:, None, :]).astype(np.float32)
        px = (np.arange(bw, dtype=np.float32) * resolution)[None, None, :]
        py = (np.arange(bh, dtype=np.float32) * resolution)[None, :, None]
        pos = np.ones((len(idx), bh, bw), dtype=bool)
        neg = np.ones((len(idx), bh, bw), dtype=bool)
        for k in range(3):
            p0 = t[:, k]
            p1 = t[:, (k + 1) % 3]
            ex = (p1[:, 0] - p0[:, 0])[:, None, None]
            ey = (p1[:, 1] - p0[:, 1])[:, None, None]
            e = ex * (py - p0[:, 1, None, None]) - ey * (px - p0[:, 0, None, None])
            pos &= e >= 0
            neg &= e <= 0
        inside = pos | neg
        inside &= np.arange(bw)[None, None, :] <= (size[idx, 0] - 1)[:, None, None]
        inside &= np.arange(bh)[None, :, None] <= (size[idx, 1] - 1)[:, None, None]
        k_, jj, ii = np.nonzero(inside)
        mask[lo[idx, 1][k_] + jj, lo[idx, 0][k_] + ii] = True


def quads_to_triangles(quads: np.ndarray) -> np.ndarray:
    """Split ``(Q, 4, 2)`` quads into ``(2Q, 3, 2)`` triangles.

    Each quad is covered by the fan (0,1,2)+(0,2,3); a slightly non-convex
    quad (the inside of a tight turn) is still covered where CarRacing draws it.
    """
    q = np.asarray(quads, dtype=np.float64)
    t1 = q[:, [0, 1, 2]]
    t2 = q[:, [0, 2, 3]]
    return np.concatenate([t1, t2], axis=0)
