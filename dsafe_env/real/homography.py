"""Planar homography between the world ground plane and the pixels of a top-down photograph.

Paper Sec. III-B: ``[u, v, 1]^T ~ H [x, y, 1]^T`` with ``H`` estimated from
four (or more) point correspondences, e.g. AprilTag corners in the photograph
and their motion-capture positions on the floor.

The estimate is the normalised direct linear transform (DLT) of Hartley &
Zisserman (Alg. 4.2): both point sets are translated to their centroid and
scaled to a mean distance of sqrt(2), the 2N x 9 DLT system is solved by SVD,
and the result is de-normalised. With more than four points the SVD solution
is the algebraic least-squares fit; it is then refined by minimising the
reprojection error in pixels (``scipy.optimize.least_squares``), the
maximum-likelihood estimate under Gaussian pixel noise.

Why numpy and not OpenCV's ``findHomography``: the DLT is a few dozen lines,
and OpenCV would be a large binary dependency used for nothing else. RANSAC
against outlier correspondences (OpenCV's main extra) is not needed for a
handful of hand-measured markers: outliers show up in
:meth:`Homography.reprojection_error`, which the caller should inspect.
"""

from __future__ import annotations

import json
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

# Relative tolerances for degeneracy checks on normalised coordinates (mean radius sqrt(2)).
_REPEAT_TOL = 1e-6
_COLLINEAR_TOL = 1e-6
_RANK_TOL = 1e-8


def _as_points(pts: np.ndarray, name: str) -> np.ndarray:
    p = np.asarray(pts, dtype=np.float64)
    if p.ndim != 2 or p.shape[1] != 2:
        raise ValueError(f"{name} must have shape (N, 2), got {p.shape}")
    if not np.all(np.isfinite(p)):
        raise ValueError(f"{name} contains non-finite values")
    return p


def _normaliser(p: np.ndarray) -> np.ndarray:
    """Similarity ``T`` that moves ``p`` to its centroid with mean distance sqrt(2) (Hartley)."""
    c = p.mean(axis=0)
    d = np.linalg.norm(p - c, axis=1).mean()
    s = np.sqrt(2.0) / d
    return np.array([[s, 0.0, -s * c[0]], [0.0, s, -s * c[1]], [0.0, 0.0, 1.0]])


def _apply(h: np.ndarray, p: np.ndarray) -> np.ndarray:
    """``Pi(h [p, 1]^T)`` for points ``(..., 2)``; raises where a point maps to infinity."""
    q = p @ h[:, :2].T + h[:, 2]
    w = q[..., 2]
    scale = np.abs(q[..., :2]).max(axis=-1, initial=0.0) if q.size else 0.0
    if np.any(np.abs(w) <= 1e-12 * np.maximum(scale, 1.0)):
        raise ValueError("some points lie on the homography's line at infinity (the horizon): no finite image")
    return q[..., :2] / w[..., None]


def _check_general_position(p: np.ndarray, name: str) -> None:
    """Clear errors for repeated and collinear points (``p`` already normalised)."""
    n = len(p)
    d = np.linalg.norm(p[:, None] - p[None], axis=-1)
    i, j = np.nonzero(np.triu(d < _REPEAT_TOL, k=1))
    if len(i):
        raise ValueError(f"{name} has repeated points (indices {int(i[0])} and {int(j[0])}): need distinct points")
    # all points on one line: the second singular value of the centred points vanishes
    sv = np.linalg.svd(p - p.mean(axis=0), compute_uv=False)
    if sv[1] <= _COLLINEAR_TOL * sv[0]:
        raise ValueError(f"{name} are all collinear: a homography needs four points with no three on a line")
    if n == 4:
        for k in range(4):
            a, b, c = (p[m] for m in range(4) if m != k)
            area2 = abs((b[0] - a[0]) * (c[1] - a[1]) - (b[1] - a[1]) * (c[0] - a[0]))
            if area2 <= _COLLINEAR_TOL:
                idx = [m for m in range(4) if m != k]
                raise ValueError(f"{name}: points {idx} are collinear; with four points no three may be on a line")


@dataclass(frozen=True, eq=False)
class Homography:
    """World-to-pixel homography ``H`` (3x3, ``H[2, 2] = 1``) of a top-down photograph (Sec. III-B).

    Attributes:
        matrix: ``H``, mapping world ``(x, y, 1)`` to homogeneous pixel ``(u, v, w)``;
            ``u`` is the column and ``v`` the row (downwards) of the photograph.
        rms_error: root-mean-square reprojection error (pixels) on the
            correspondences it was fitted to (``nan`` if not fitted).
    """

    matrix: np.ndarray
    rms_error: float = float("nan")
    _inverse: np.ndarray = field(init=False, repr=False, compare=False)

    def __post_init__(self) -> None:
        h = np.array(self.matrix, dtype=np.float64)
        if h.shape != (3, 3) or not np.all(np.isfinite(h)):
            raise ValueError(f"matrix must be a finite 3x3 array, got shape {h.shape}")
        sv = np.linalg.svd(h, compute_uv=False)
        if sv[-1] <= 1e-12 * sv[0]:
            raise ValueError("matrix is singular: it does not map the plane one-to-one")
        if abs(h[2, 2]) > 1e-12 * sv[0]:
            h = h / h[2, 2]
        h.setflags(write=False)
        inv = np.linalg.inv(h)
        inv.setflags(write=False)
        object.__setattr__(self, "matrix", h)
        object.__setattr__(self, "_inverse", inv)

    # ------------------------------------------------------------------ build
    @classmethod
    def from_correspondences(
        cls, world_pts: np.ndarray, pixel_pts: np.ndarray, refine: bool = True
    ) -> Homography:
        """Estimate ``H`` from ``N >= 4`` pairs ``world_pts[k] -> pixel_pts[k]`` (each ``(N, 2)``).

        Normalised DLT, then (``refine`` and ``N > 4``) least-squares
        refinement of the pixel reprojection error. Raises ``ValueError`` for
        fewer than four pairs, repeated or collinear points, or a configuration
        that does not determine a one-to-one homography.
        """
        w = _as_points(world_pts, "world_pts")
        p = _as_points(pixel_pts, "pixel_pts")
        if len(w) != len(p):
            raise ValueError(f"world_pts and pixel_pts must have the same length, got {len(w)} and {len(p)}")
        if len(w) < 4:
            raise ValueError(f"a homography needs at least 4 point correspondences, got {len(w)}")
        tw, tp = _normaliser(w), _normaliser(p)
        wn = w @ tw[:2, :2].T + tw[:2, 2]
        pn = p @ tp[:2, :2].T + tp[:2, 2]
        _check_general_position(wn, "world_pts")
        _check_general_position(pn, "pixel_pts")
        n = len(w)
        x, y = wn[:, 0], wn[:, 1]
        u, v = pn[:, 0], pn[:, 1]
        zero, one = np.zeros(n), np.ones(n)
        a = np.empty((2 * n, 9))
        a[0::2] = np.stack([-x, -y, -one, zero, zero, zero, u * x, u * y, u], axis=1)
        a[1::2] = np.stack([zero, zero, zero, -x, -y, -one, v * x, v * y, v], axis=1)
        _, sv, vt = np.linalg.svd(a)
        if len(sv) >= 9 and sv[7] <= _RANK_TOL * sv[0]:
            raise ValueError("the correspondences do not determine a unique homography (degenerate configuration)")
        hn = vt[-1].reshape(3, 3)
        sv_h = np.linalg.svd(hn, compute_uv=False)
        if sv_h[-1] <= 1e-6 * sv_h[0]:
            raise ValueError(
                "the best-fitting homography is singular: the world and pixel points are not related by a "
                "one-to-one projective map (e.g. three points collinear in one set but not the other)"
            )
        if refine and n > 4:
            hn = _refine(hn / hn[2, 2], wn, pn)
        h = np.linalg.inv(tp) @ hn @ tw
        out = cls(h)
        err = out.reprojection_error(w, p)
        return cls(out.matrix, rms_error=float(np.sqrt(np.mean(err**2))))

    @classmethod
    def from_scale(cls, scale: float, image_height: int, origin: tuple[float, float] = (0.0, 0.0)) -> Homography:
        """An orthographic photo: ``scale`` world units per pixel, north up.

        World ``origin`` is the bottom-left corner of the image (the outer
        edge of its bottom-left pixel), ``x`` to the right and ``y`` upwards;
        pixel ``(u, v)`` is the centre of column ``u``, row ``v`` (down).
        """
        if not (np.isfinite(scale) and scale > 0):
            raise ValueError(f"scale must be a positive number of world units per pixel, got {scale!r}")
        if int(image_height) != image_height or image_height < 1:
            raise ValueError(f"image_height must be a positive integer, got {image_height!r}")
        k = 1.0 / scale
        x0, y0 = float(origin[0]), float(origin[1])
        # u = (x - x0)/s - 0.5,  v = image_height - 0.5 - (y - y0)/s
        return cls(np.array([[k, 0.0, -k * x0 - 0.5], [0.0, -k, image_height - 0.5 + k * y0], [0.0, 0.0, 1.0]]))

    # ---------------------------------------------------------------- mapping
    def world_to_pixel(self, pts: np.ndarray) -> np.ndarray:
        """Pixel ``(u, v)`` of world points ``(..., 2)``."""
        return _apply(self.matrix, self._points(pts))

    def pixel_to_world(self, pts: np.ndarray) -> np.ndarray:
        """World ``(x, y)`` of pixel points ``(..., 2)``."""
        return _apply(self._inverse, self._points(pts))

    def jacobian(self, world_pt: np.ndarray) -> np.ndarray:
        """``d(u, v) / d(x, y)`` (2x2) at one world point: the local scale and rotation of the photo."""
        h = self.matrix
        x, y = self._points(world_pt).reshape(2)
        q = h @ np.array([x, y, 1.0])
        u, v = q[0] / q[2], q[1] / q[2]
        return (h[:2, :2] - np.outer([u, v], h[2, :2])) / q[2]

    def reprojection_error(self, world_pts: np.ndarray, pixel_pts: np.ndarray) -> np.ndarray:
        """Pixel distance between ``H(world_pts[k])`` and ``pixel_pts[k]``, shape ``(N,)``."""
        w = _as_points(world_pts, "world_pts")
        p = _as_points(pixel_pts, "pixel_pts")
        if len(w) != len(p):
            raise ValueError(f"world_pts and pixel_pts must have the same length, got {len(w)} and {len(p)}")
        return np.linalg.norm(self.world_to_pixel(w) - p, axis=1)

    @staticmethod
    def _points(pts: np.ndarray) -> np.ndarray:
        p = np.asarray(pts, dtype=np.float64)
        if p.shape[-1:] != (2,):
            raise ValueError(f"points must have shape (..., 2), got {p.shape}")
        return p

    # -------------------------------------------------------------------- io
    def save(self, path: str | Path) -> None:
        """Write ``H`` (and its fit error) as JSON."""
        data = {"matrix": self.matrix.tolist(), "rms_error": None if np.isnan(self.rms_error) else self.rms_error}
        Path(path).write_text(json.dumps(data, indent=2))

    @classmethod
    def load(cls, path: str | Path) -> Homography:
        """Read a homography written by :meth:`save`."""
        data = json.loads(Path(path).read_text())
        if "matrix" not in data:
            raise ValueError(f"{path} has no 'matrix' entry: not a homography file")
        rms = data.get("rms_error")
        return cls(np.asarray(data["matrix"], dtype=np.float64), rms_error=float("nan") if rms is None else rms)


def _refine(hn: np.ndarray, wn: np.ndarray, pn: np.ndarray) -> np.ndarray:
    """Minimise the (normalised) pixel reprojection error over ``H`` with ``H[2, 2] = 1`` fixed."""
    from scipy.optimize import least_squares

    def residual(h8: np.ndarray) -> np.ndarray:
        h = np.append(h8, 1.0).reshape(3, 3)
        q = wn @ h[:, :2].T + h[:, 2]
        return (q[:, :2] / q[:, 2:3] - pn).ravel()

    sol = least_squares(residual, hn.ravel()[:8], method="lm")
    return np.append(sol.x, 1.0).reshape(3, 3)
