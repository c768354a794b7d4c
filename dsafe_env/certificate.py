"""The map-based safety certificate ``V`` (paper Sec. II-F, Fig. 3).

``V`` is a signed distance field (SDF) of the drivable surface, sampled on a
regular grid in world units:

* ``V(p) > 0`` on the drivable surface (track minus obstacles),
* ``V(p) = 0`` on its edge,
* ``V(p) < 0`` on grass and inside obstacles.

The grid comes from an exact Euclidean distance transform
(:func:`scipy.ndimage.distance_transform_edt`) of a boolean drivable mask, and
is queried with bilinear interpolation so that ``V`` and its spatial gradient
are continuous inside a cell. Two query paths share the same grid:

* :meth:`SafetyCertificate.value`, :meth:`SafetyCertificate.gradient` and
  :meth:`SafetyCertificate.value_and_gradient` in numpy (the last is the
  safety guidance's value and gradient, Eq. 5/12), and
* :meth:`SafetyCertificate.value_torch`, differentiable with respect to the
  positions (used by the risk score, Eq. 3-4).

Positions outside the grid get :attr:`SafetyCertificate.outside_value` (a
negative constant) and zero gradient, so a rollout that leaves the map can
never produce a NaN or an infinite guidance step.

Grid convention: sample ``grid[j, i]`` sits at world position
``(origin[0] + i * resolution, origin[1] + j * resolution)``; a mask cell is
the square of side ``resolution`` centred on its sample.
"""

from __future__ import annotations

import threading
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Any

import numba
import numpy as np
from scipy.ndimage import distance_transform_edt

from dsafe_env.kinematics import kernel_array

if TYPE_CHECKING:  # torch is imported lazily: `import dsafe_env` stays light.
    import torch


@numba.njit(cache=True)
def _bilinear_kernel(grid, x0, y0, resolution, outside_value, p, v, slope):  # pragma: no cover  (compiled)
    """Bilinear ``V`` at the ``N`` world positions ``p`` ``(N, 2)`` into ``v`` ``(N,)``, and its slope into ``slope``
    ``(N, 2)`` unless that has no rows: on the cell ``(i0, j0)`` with fractions ``(t, u)``,
    ``V = g00 + t dx + u dy + t u twist``. Outside the grid (or at NaN) ``V`` is ``outside_value``, its slope 0."""
    h, w = grid.shape
    with_slope = slope.shape[0] > 0
    for n in range(p.shape[0]):
        fi, fj = (p[n, 0] - x0) / resolution, (p[n, 1] - y0) / resolution
        if not (0.0 <= fi <= w - 1 and 0.0 <= fj <= h - 1):
            v[n] = outside_value
            if with_slope:
                slope[n, 0] = slope[n, 1] = 0.0
            continue
        i0, j0 = min(int(fi), w - 2), min(int(fj), h - 2)
        t, u = fi - i0, fj - j0
        g00, g10, g01, g11 = grid[j0, i0], grid[j0, i0 + 1], grid[j0 + 1, i0], grid[j0 + 1, i0 + 1]
        dx, dy = g10 - g00, g01 - g00
        twist = g11 - g10 - dy
        v[n] = g00 + t * dx + u * dy + t * u * twist
        if with_slope:
            slope[n, 0] = (dx + u * twist) / resolution
            slope[n, 1] = (dy + t * twist) / resolution


def warm_up_kernels() -> None:
    """Compile :func:`_bilinear_kernel`, or load it from numba's on-disk cache, now rather than at the first query
    of a control loop (:func:`dsafe_env.kinematics.warm_up_kernels`)."""
    SafetyCertificate(np.zeros((2, 2), dtype=np.float32), (0.0, 0.0), 1.0, -1.0).value_and_gradient(np.zeros((1, 2)))


def signed_distance_grid(mask: np.ndarray, resolution: float) -> np.ndarray:
    """Signed distance (world units) of every cell centre to the edge of ``mask``.

    Uses two exact Euclidean distance transforms (inside and outside). The
    edge of a boolean raster lies half a cell from the centres of the cells on
    either side of it, so half a cell is subtracted: the zero crossing then
    falls exactly on the edge between a True and a False cell.
    """
    mask = np.asarray(mask, dtype=bool)
    if mask.ndim != 2:
        raise ValueError(f"mask must be 2-D, got shape {mask.shape}")
    if not mask.any():
        raise ValueError("mask has no drivable cell: the certificate would be negative everywhere")
    if mask.all():
        raise ValueError("mask has no non-drivable cell: the certificate has no edge")
    out: dict[int, np.ndarray] = {}

    def run(key: int, m: np.ndarray) -> None:
        # feature transform only: the index of the nearest cell of the other label
        out[key] = distance_transform_edt(m, return_distances=False, return_indices=True)

    # scipy's EDT releases the GIL for most of its work: the inside and the
    # outside transforms run side by side on two cores.
    worker = threading.Thread(target=run, args=(1, ~mask))
    worker.start()
    run(0, mask)
    worker.join()
    # Inside and outside cells are disjoint: one distance computation serves both.
    nearest = np.where(mask[None], out[0], out[1])
    h, w = mask.shape
    dj = nearest[0] - np.arange(h, dtype=nearest.dtype)[:, None]
    di = nearest[1] - np.arange(w, dtype=nearest.dtype)[None, :]
    dist = np.sqrt((dj * dj + di * di).astype(np.float32))
    dist -= 0.5
    dist *= np.float32(resolution)
    return np.where(mask, dist, -dist)


@dataclass(eq=False)
class SafetyCertificate:
    """Signed-distance safety certificate on a grid (Sec. II-F).

    Attributes:
        grid: ``(H, W)`` float32 signed distances in world units.
        origin: world position ``(x, y)`` of sample ``grid[0, 0]``.
        resolution: world units per cell (> 0).
        outside_value: value returned outside the grid (negative).
    """

    grid: np.ndarray
    origin: tuple[float, float]
    resolution: float
    outside_value: float
    _torch_cache: dict[Any, Any] = field(default_factory=dict, repr=False)

    def __post_init__(self) -> None:
        self.grid = np.ascontiguousarray(self.grid, dtype=np.float32)
        if self.grid.ndim != 2 or min(self.grid.shape) < 2:
            raise ValueError(f"grid must be 2-D with at least 2x2 cells, got shape {self.grid.shape}")
        if not np.all(np.isfinite(self.grid)):
            raise ValueError("grid contains non-finite values")
        if not (np.isfinite(self.resolution) and self.resolution > 0):
            raise ValueError(f"resolution must be a positive number, got {self.resolution!r}")
        if not (np.isfinite(self.outside_value) and self.outside_value < 0):
            raise ValueError(f"outside_value must be negative, got {self.outside_value!r}")
        self.origin = (float(self.origin[0]), float(self.origin[1]))
        self.resolution = float(self.resolution)
        self.outside_value = float(self.outside_value)

    # ------------------------------------------------------------------ build
    @classmethod
    def from_mask(
        cls,
        mask: np.ndarray,
        origin: tuple[float, float],
        resolution: float,
        outside_value: float | None = None,
    ) -> SafetyCertificate:
        """Build the certificate of a boolean drivable mask (``mask[j, i]``).

        ``outside_value`` defaults to the most negative value on the grid's
        border: a point outside the grid is at least that far from the road.
        """
        if not (np.isfinite(resolution) and resolution > 0):
            raise ValueError(f"resolution must be a positive number, got {resolution!r}")
        grid = signed_distance_grid(mask, resolution)
        if outside_value is None:
            border = np.concatenate([grid[0], grid[-1], grid[:, 0], grid[:, -1]])
            outside_value = min(float(border.min()), -float(resolution))
        return cls(grid=grid, origin=origin, resolution=resolution, outside_value=outside_value)

    # ------------------------------------------------------------ transforms
    @property
    def shape(self) -> tuple[int, int]:
        """Grid shape ``(H, W)``."""
        return self.grid.shape  # type: ignore[return-value]

    @property
    def extent(self) -> tuple[float, float, float, float]:
        """World extent of the samples ``(x_min, x_max, y_min, y_max)``."""
        h, w = self.grid.shape
        x0, y0 = self.origin
        return (x0, x0 + (w - 1) * self.resolution, y0, y0 + (h - 1) * self.resolution)

    def world_to_grid(self, p: np.ndarray) -> np.ndarray:
        """Continuous grid coordinates ``(i, j)`` (column, row) of world points ``(..., 2)``."""
        p = np.asarray(p, dtype=np.float64)
        return (p - np.asarray(self.origin)) / self.resolution

    def grid_to_world(self, ij: np.ndarray) -> np.ndarray:
        """World points of continuous grid coordinates ``(..., 2)`` as ``(i, j)``."""
        return np.asarray(ij, dtype=np.float64) * self.resolution + np.asarray(self.origin)

    # --------------------------------------------------------- numpy queries
    def _lookup(self, p: np.ndarray, *, gradient: bool) -> tuple[np.ndarray, np.ndarray | None]:
        """``(V, dV/dp)`` at world positions ``(..., 2)`` through :func:`_bilinear_kernel` (the slope only with
        ``gradient``)."""
        p = np.asarray(p, dtype=np.float64)
        if p.shape[-1:] != (2,):
            raise ValueError(f"positions must have shape (..., 2), got {p.shape}")
        flat = kernel_array(p, (-1, 2))
        v = np.empty(len(flat))
        slope = np.empty((len(flat), 2)) if gradient else np.empty((0, 2))
        _bilinear_kernel(self.grid, self.origin[0], self.origin[1], self.resolution, self.outside_value, flat, v,
                         slope)
        return v.reshape(p.shape[:-1]), slope.reshape(p.shape) if gradient else None

    def value(self, p: np.ndarray) -> np.ndarray | float:
        """Bilinear ``V(p)`` for world positions of shape ``(..., 2)``."""
        v = self._lookup(p, gradient=False)[0]
        return float(v) if v.ndim == 0 else v

    def gradient(self, p: np.ndarray) -> np.ndarray:
        """Spatial gradient ``(dV/dx, dV/dy)`` of the bilinear ``V`` at ``(..., 2)``; zero outside."""
        return self.value_and_gradient(p)[1]

    def value_and_gradient(self, p: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """``(V(p), dV/dp)`` for world positions ``(..., 2)``: :meth:`value` and :meth:`gradient` in one lookup.

        The gradient is the bilinear patch's, zero outside the grid (where ``V`` is :attr:`outside_value`).
        """
        return self._lookup(p, gradient=True)

    # --------------------------------------------------------- torch queries
    def _torch_grid(self, dtype: torch.dtype, device: torch.device) -> torch.Tensor:
        import torch

        key = (dtype, device)
        if key not in self._torch_cache:
            self._torch_cache[key] = torch.as_tensor(self.grid, dtype=dtype, device=device)
        return self._torch_cache[key]

    def _bilinear_torch(self, p: torch.Tensor):
        """``(inside, V inside the grid)`` of positions ``(..., 2)``, differentiable in ``p``."""
        import torch

        if p.shape[-1] != 2:
            raise ValueError(f"positions must have shape (..., 2), got {tuple(p.shape)}")
        g = self._torch_grid(p.dtype, p.device)
        h, w = g.shape
        fi = (p[..., 0] - self.origin[0]) / self.resolution
        fj = (p[..., 1] - self.origin[1]) / self.resolution
        inside = (fi >= 0) & (fi <= w - 1) & (fj >= 0) & (fj <= h - 1)
        # Clamp before indexing so that outside points (and NaN) index safely;
        # torch.where then cuts their gradient to zero.
        fi_c = torch.nan_to_num(fi).clamp(0, w - 1)
        fj_c = torch.nan_to_num(fj).clamp(0, h - 1)
        i0 = fi_c.detach().floor().long().clamp(max=w - 2)
        j0 = fj_c.detach().floor().long().clamp(max=h - 2)
        t = fi_c - i0.to(p.dtype)
        u = fj_c - j0.to(p.dtype)
        flat = g.reshape(-1)
        idx = j0 * w + i0
        g00 = flat[idx]
        g10 = flat[idx + 1]
        g01 = flat[idx + w]
        g11 = flat[idx + w + 1]
        v = (1 - t) * (1 - u) * g00 + t * (1 - u) * g10 + (1 - t) * u * g01 + t * u * g11
        return inside, v

    def value_torch(self, p: torch.Tensor) -> torch.Tensor:
        """Bilinear ``V(p)`` for a tensor of positions ``(..., 2)``, differentiable in ``p``.

        Outside the grid the result is :attr:`outside_value` with zero gradient. When no gradient is asked for
        (``torch.no_grad``, or positions that do not require one), the same value comes from numpy (:meth:`value`),
        several times faster on the few hundred positions of a rollout.
        """
        import torch

        if not (torch.is_grad_enabled() and p.requires_grad):
            return torch.from_numpy(np.asarray(self.value(p.detach().cpu().numpy()))).to(p.dtype)
        inside, v = self._bilinear_torch(p)
        return torch.where(inside, v, torch.full_like(v, self.outside_value))

    # ---------------------------------------------------------------- misc
    def state_dict(self) -> dict[str, Any]:
        """Plain arrays and numbers, e.g. for ``np.savez``."""
        return {
            "grid": self.grid,
            "origin": np.asarray(self.origin),
            "resolution": self.resolution,
            "outside_value": self.outside_value,
        }

    @classmethod
    def from_state_dict(cls, d: dict[str, Any]) -> SafetyCertificate:
        """Inverse of :meth:`state_dict`."""
        origin = np.asarray(d["origin"], dtype=np.float64)
        return cls(
            grid=np.asarray(d["grid"]),
            origin=(float(origin[0]), float(origin[1])),
            resolution=float(d["resolution"]),
            outside_value=float(d["outside_value"]),
        )
