"""Rectangular obstacles on the track surface and their placement from the episode's seed."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class Obstacle:
    """A rectangular block, ``length`` along ``heading`` and ``width`` across it (world units)."""

    x: float
    y: float
    heading: float
    length: float
    width: float

    @property
    def center(self) -> np.ndarray:
        return np.array([self.x, self.y])

    def corners(self) -> np.ndarray:
        """The four corners ``(4, 2)``, counter-clockwise."""
        c, s = np.cos(self.heading), np.sin(self.heading)
        fwd = np.array([c, s]) * self.length / 2
        left = np.array([-s, c]) * self.width / 2
        ctr = self.center
        return np.stack([ctr - fwd - left, ctr + fwd - left, ctr + fwd + left, ctr - fwd + left])

    def signed_distance(self, p: np.ndarray) -> np.ndarray:
        """Exact signed distance from points ``(..., 2)`` to the rectangle (negative inside)."""
        p = np.asarray(p, dtype=np.float64)
        c, s = np.cos(self.heading), np.sin(self.heading)
        dx, dy = p[..., 0] - self.x, p[..., 1] - self.y
        lx = np.abs(c * dx + s * dy) - self.length / 2
        ly = np.abs(-s * dx + c * dy) - self.width / 2
        outside = np.hypot(np.maximum(lx, 0), np.maximum(ly, 0))
        inside = np.minimum(np.maximum(lx, ly), 0)
        return outside + inside

    def as_array(self) -> np.ndarray:
        """``[x, y, heading, length, width]``."""
        return np.array([self.x, self.y, self.heading, self.length, self.width])


def place_obstacles(
    rng: np.random.Generator,
    centerline: np.ndarray,
    headings: np.ndarray,
    half_width: float,
    count: int,
    *,
    length: float,
    width: float,
    start_clearance: float,
    min_spacing: float,
) -> list[Obstacle]:
    """Place ``count`` obstacles on the road from ``rng`` (deterministic per seed).

    * never within ``start_clearance`` world units of the start (ahead of it
      or, on the closing stretch of the lap, behind it);
    * consecutive obstacles at least ``min_spacing`` apart along the track;
    * each block lies fully on the road and its lateral offset is drawn so that
      the wider of the two gaps beside it is at least ``half_width - width/2``.

    Fewer than ``count`` obstacles are placed only if the track is too short
    to respect the spacing; the caller decides whether that is an error.
    """
    seg = np.linalg.norm(np.diff(centerline, axis=0, append=centerline[:1]), axis=1)
    s = np.concatenate([[0.0], np.cumsum(seg[:-1])])  # arc length of each point
    total = s[-1] + seg[-1]
    allowed = np.nonzero((s > start_clearance) & (s < total - start_clearance / 2))[0]
    chosen: list[int] = []
    for idx in rng.permutation(allowed):
        if len(chosen) == count:
            break
        d = np.abs(s[idx] - s[np.array(chosen, dtype=int)])
        d = np.minimum(d, total - d)
        if np.all(d >= min_spacing):
            chosen.append(int(idx))
    chosen.sort()
    max_offset = half_width - width / 2
    out = []
    for idx in chosen:
        offset = rng.uniform(-max_offset, max_offset)
        h = float(headings[idx])
        left = np.array([-np.sin(h), np.cos(h)])
        ctr = centerline[idx] + offset * left
        out.append(Obstacle(float(ctr[0]), float(ctr[1]), h, float(length), float(width)))
    return out
