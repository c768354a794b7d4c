"""Track maps from a top-down photograph of a taped track (paper Sec. III-B/C, Fig. 3).

The photograph shows the floor, two tape lines bounding a closed loop, and
obstacles marked as blocks of a known colour. :meth:`TrackMap.from_image`

1. classifies tape and obstacle pixels by their colour distance to the
   configured colours (after a light Gaussian smoothing against sensor
   noise), removes specks and closes small gaps in the tape;
2. takes as road the connected region of non-tape pixels that contains the
   given seed points, or by default the largest such region that does not
   touch the photo's border (the ring between the two tapes; the floor
   outside touches the border);
3. resamples the pixel labels onto a world-aligned grid through the
   homography (the certificate's convention: sample ``[j, i]`` at world
   ``(origin[0] + i * res, origin[1] + j * res)``, row index = +y);
4. builds the same :class:`~dsafe_env.certificate.SafetyCertificate` as the
   simulator, from the drivable mask road minus obstacles.

A loop's centreline (needed for progress and start poses) is either given or
extracted as the mid-line between the outer floor and the inner island: the
zero level set of the difference of their distance transforms, traced with
``contourpy`` (matplotlib's contouring engine). Obstacles are returned as
:class:`~dsafe_env.obstacles.Obstacle` rectangles fitted to each blob.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
from scipy import ndimage

from dsafe_env.certificate import SafetyCertificate, signed_distance_grid
from dsafe_env.obstacles import Obstacle
from dsafe_env.real.homography import Homography


@dataclass(frozen=True)
class SegmentationConfig:
    """Colour thresholds and clean-up of :meth:`TrackMap.from_image` (pixels, RGB 0-255).

    A pixel is tape when its RGB distance to ``tape_color`` is below
    ``tape_tolerance``, an obstacle likewise; measure the colours on your photo.
    """

    tape_color: tuple[float, float, float] = (35, 80, 200)
    tape_tolerance: float = 80.0  # RGB distance (> 0)
    obstacle_color: tuple[float, float, float] = (205, 35, 35)
    obstacle_tolerance: float = 80.0  # RGB distance (> 0)
    smoothing_sigma: float = 0.7  # Gaussian blur before thresholding (pixels, >= 0)
    close_radius: int = 2  # closing of the tape mask: seals gaps up to ~2x this (pixels, >= 0)
    min_blob_area: int = 12  # tape / obstacle blobs smaller than this are noise (pixels, >= 0)

    def __post_init__(self) -> None:
        for name in ("tape_color", "obstacle_color"):
            c = np.asarray(getattr(self, name), dtype=np.float64)
            if c.shape != (3,) or not np.all((c >= 0) & (c <= 255)):
                raise ValueError(f"SegmentationConfig.{name} must be an RGB triple in [0, 255], "
                                 f"got {getattr(self, name)!r}")
        for name in ("tape_tolerance", "obstacle_tolerance"):
            v = getattr(self, name)
            if not (np.isfinite(v) and v > 0):
                raise ValueError(f"SegmentationConfig.{name} must be a positive RGB distance, got {v!r}")
        if not (np.isfinite(self.smoothing_sigma) and self.smoothing_sigma >= 0):
            raise ValueError(f"SegmentationConfig.smoothing_sigma must be >= 0, got {self.smoothing_sigma!r}")
        for name in ("close_radius", "min_blob_area"):
            v = getattr(self, name)
            if isinstance(v, bool) or int(v) != v or v < 0:
                raise ValueError(f"SegmentationConfig.{name} must be a non-negative integer, got {v!r}")


@dataclass
class PixelSegmentation:
    """Per-pixel labels of the photograph (``(H, W)`` bool, row 0 at the top)."""

    tape: np.ndarray
    road: np.ndarray  # road surface between the tapes, obstacles included
    obstacles: np.ndarray

    @property
    def drivable(self) -> np.ndarray:
        return self.road & ~self.obstacles


@dataclass(eq=False)
class TrackMap:
    """A drivable map on a world-aligned grid, and the safety certificate built from it.

    Attributes:
        road_mask: ``(H, W)`` bool, the road surface (obstacles included), ``[j, i]`` at
            world ``(origin[0] + i * resolution, origin[1] + j * resolution)``.
        obstacle_mask: ``(H, W)`` bool, obstacle blocks.
        origin, resolution: the grid (world units).
        centerline: ``(N, 2)`` world points in driving order (a closed loop).
        half_width: median road half width along the centreline (world units).
        obstacles: rectangles fitted to the obstacle blobs.
        homography: world-to-pixel map of the source photograph, if any.
        segmentation: the photograph's pixel labels, if built from one.
    """

    road_mask: np.ndarray
    obstacle_mask: np.ndarray
    origin: tuple[float, float]
    resolution: float
    centerline: np.ndarray
    half_width: float
    obstacles: list[Obstacle] = field(default_factory=list)
    homography: Homography | None = None
    segmentation: PixelSegmentation | None = field(default=None, repr=False)
    _certificates: dict[float, SafetyCertificate] = field(default_factory=dict, repr=False)
    _cache: dict[str, SafetyCertificate] = field(default_factory=dict, repr=False)

    def __post_init__(self) -> None:
        self.road_mask = np.asarray(self.road_mask, dtype=bool)
        self.obstacle_mask = np.asarray(self.obstacle_mask, dtype=bool)
        if self.road_mask.ndim != 2 or self.road_mask.shape != self.obstacle_mask.shape:
            raise ValueError(f"road_mask and obstacle_mask must be 2-D of one shape, got "
                             f"{self.road_mask.shape} and {self.obstacle_mask.shape}")
        if not (self.road_mask & ~self.obstacle_mask).any():
            raise ValueError("the map has no drivable cell (road minus obstacles is empty)")
        self.centerline = np.asarray(self.centerline, dtype=np.float64)
        if self.centerline.ndim != 2 or self.centerline.shape[1] != 2 or len(self.centerline) < 3:
            raise ValueError(f"centerline must have shape (N >= 3, 2), got {self.centerline.shape}")
        self.origin = (float(self.origin[0]), float(self.origin[1]))
        self.resolution = float(self.resolution)

    # ------------------------------------------------------------- building
    @classmethod
    def from_masks(
        cls,
        road_mask: np.ndarray,
        obstacle_mask: np.ndarray,
        origin: tuple[float, float],
        resolution: float,
        *,
        centerline: np.ndarray | None = None,
        direction: str = "ccw",
        start_point: tuple[float, float] | None = None,
        centerline_spacing: float | None = None,
        homography: Homography | None = None,
        segmentation: PixelSegmentation | None = None,
    ) -> TrackMap:
        """A map from world-grid masks; the centreline is extracted when not given (module docstring).

        ``homography`` and ``segmentation`` are kept as provenance (see :meth:`from_image`).
        """
        if not (np.isfinite(resolution) and resolution > 0):
            raise ValueError(f"resolution must be a positive number, got {resolution!r}")
        road = np.asarray(road_mask, dtype=bool)
        obst = np.asarray(obstacle_mask, dtype=bool) & road
        if not (road & ~obst).any():
            raise ValueError("the map has no drivable cell (road minus obstacles is empty)")
        if centerline is None:
            spacing = 2.0 * resolution if centerline_spacing is None else float(centerline_spacing)
            centerline = extract_centerline(road, origin, resolution, spacing, direction, start_point)
        road_cert = SafetyCertificate(signed_distance_grid(road, resolution), origin, resolution, -resolution)
        half_width = float(np.median(road_cert.value(np.asarray(centerline))))
        if half_width <= 0:
            raise ValueError("the centreline does not run on the road (median signed distance <= 0)")
        return cls(road, obst, origin, resolution, centerline, half_width,
                   obstacles=fit_obstacles(obst, origin, resolution), homography=homography,
                   segmentation=segmentation)

    @classmethod
    def from_image(
        cls,
        image: str | Path | np.ndarray,
        homography: Homography | float,
        resolution: float,
        *,
        segmentation: SegmentationConfig | None = None,
        seed_points: np.ndarray | None = None,
        margin: float | None = None,
        centerline: np.ndarray | None = None,
        direction: str = "ccw",
        start_point: tuple[float, float] | None = None,
        centerline_spacing: float | None = None,
    ) -> TrackMap:
        """Segment a top-down photograph and build its map (module docstring).

        Args:
            image: path of an RGB(A) image, or an ``(H, W, 3)`` uint8 array (row 0 at the top).
            homography: world-to-pixel :class:`Homography`, or a float: world units per
                pixel of an orthographic, north-up photo (world origin at its bottom-left).
            resolution: world units per cell of the map grid (> 0).
            segmentation: colours and clean-up (:class:`SegmentationConfig`).
            seed_points: ``(K, 2)`` world points on the road: the road is the union of their
                regions (default: the largest region not touching the photo's border).
            margin: grid margin around the road (world units, default 4 cells).
            centerline, direction, start_point, centerline_spacing: see :func:`extract_centerline`;
                a given ``centerline`` (world ``(N, 2)``, driving order) is used as is.
        """
        if not (np.isfinite(resolution) and resolution > 0):
            raise ValueError(f"resolution must be a positive number of world units per cell, got {resolution!r}")
        rgb = _load_rgb(image)
        if not isinstance(homography, Homography):
            homography = Homography.from_scale(float(homography), rgb.shape[0])
        cfg = segmentation or SegmentationConfig()
        seeds_px = None
        if seed_points is not None:
            seeds_px = homography.world_to_pixel(np.asarray(seed_points, dtype=np.float64).reshape(-1, 2))
        seg = segment_photo(rgb, cfg, seeds_px)
        margin = 4 * resolution if margin is None else float(margin)
        if not (np.isfinite(margin) and margin >= resolution):
            raise ValueError(f"margin must be at least one cell ({resolution}), got {margin!r}")
        # grid over the road's world bounding box
        vv, uu = np.nonzero(seg.road)
        corners = np.array([[uu.min() - 0.5, vv.min() - 0.5], [uu.max() + 0.5, vv.min() - 0.5],
                            [uu.max() + 0.5, vv.max() + 0.5], [uu.min() - 0.5, vv.max() + 0.5]])
        box = homography.pixel_to_world(corners)
        lo = np.floor((box.min(axis=0) - margin) / resolution) * resolution
        hi = np.ceil((box.max(axis=0) + margin) / resolution) * resolution
        shape = (int(round((hi[1] - lo[1]) / resolution)) + 1, int(round((hi[0] - lo[0]) / resolution)) + 1)
        origin = (float(lo[0]), float(lo[1]))
        road = resample_to_grid(seg.road, homography, origin, resolution, shape)
        obstacles = resample_to_grid(seg.obstacles, homography, origin, resolution, shape)
        if not (road & ~obstacles).any():
            raise ValueError(f"no drivable cell on the {resolution}-unit grid: the road is narrower than a cell? "
                             f"use a finer resolution")
        return cls.from_masks(road, obstacles, origin, resolution, centerline=centerline, direction=direction,
                              start_point=start_point, centerline_spacing=centerline_spacing,
                              homography=homography, segmentation=seg)

    # ---------------------------------------------------------- certificate
    def build_certificate(self, collision_margin: float = 0.0) -> SafetyCertificate:
        """The certificate of road minus obstacles grown by ``collision_margin`` (cached per margin).

        As in ``DSafeCarRacing-v0``, the car is a point and obstacles are grown
        by its half width, so ``V > 0`` exactly where the car's centre may be.
        """
        m = float(collision_margin)
        if not (np.isfinite(m) and m >= 0):
            raise ValueError(f"collision_margin must be a non-negative number, got {collision_margin!r}")
        if m not in self._certificates:
            blocked = self.obstacle_mask.copy()
            clearance = self._clearance()
            if m > 0 and clearance is not None:
                blocked |= clearance.grid < m
            drivable = self.road_mask & ~blocked
            if not drivable.any():
                raise ValueError(f"collision_margin {m} leaves no drivable cell")
            self._certificates[m] = SafetyCertificate.from_mask(drivable, self.origin, self.resolution)
        return self._certificates[m]

    def _clearance(self) -> SafetyCertificate | None:
        """Signed distance to the obstacles' edges (positive outside them); ``None`` without obstacles."""
        if not self.obstacle_mask.any():
            return None
        if "clearance" not in self._cache:
            self._cache["clearance"] = SafetyCertificate.from_mask(~self.obstacle_mask, self.origin, self.resolution)
        return self._cache["clearance"]

    def obstacle_clearance(self, p: np.ndarray) -> np.ndarray | float:
        """Distance from world points ``(..., 2)`` to the nearest obstacle (negative inside, inf if none).

        A collision is a clearance below the car's half width (``collision_margin``).
        """
        clearance = self._clearance()
        if clearance is None:
            p = np.asarray(p, dtype=np.float64)
            out = np.full(p.shape[:-1], np.inf)
            return float(out) if out.ndim == 0 else out
        v = np.where(self.contains(p), clearance.value(p), np.inf)  # no obstacle lies off the grid
        return float(v) if v.ndim == 0 else v

    @property
    def certificate(self) -> SafetyCertificate:
        """The certificate with no collision margin (:meth:`build_certificate`)."""
        return self.build_certificate(0.0)

    # ------------------------------------------------------------- queries
    @property
    def extent(self) -> tuple[float, float, float, float]:
        """``(x_min, x_max, y_min, y_max)`` of the grid's samples."""
        h, w = self.road_mask.shape
        x0, y0 = self.origin
        return (x0, x0 + (w - 1) * self.resolution, y0, y0 + (h - 1) * self.resolution)

    def contains(self, p: np.ndarray) -> np.ndarray | bool:
        """Whether world points ``(..., 2)`` lie on the map's grid."""
        p = np.asarray(p, dtype=np.float64)
        x0, x1, y0, y1 = self.extent
        inside = (p[..., 0] >= x0) & (p[..., 0] <= x1) & (p[..., 1] >= y0) & (p[..., 1] <= y1)
        return bool(inside) if inside.ndim == 0 else inside

    def check_inside(self, p: np.ndarray, what: str = "pose") -> None:
        """Raise ``ValueError`` naming ``what`` if a world point ``(2,)`` is off the map."""
        p = np.asarray(p, dtype=np.float64).reshape(-1)[:2]
        if not (np.all(np.isfinite(p)) and self.contains(p)):
            x0, x1, y0, y1 = self.extent
            raise ValueError(f"{what} ({p[0]:.3f}, {p[1]:.3f}) is outside the map "
                             f"x in [{x0:.3f}, {x1:.3f}], y in [{y0:.3f}, {y1:.3f}]")

    def on_road(self, p: np.ndarray) -> bool:
        """Whether a world point is on the road surface (nearest cell)."""
        i, j = np.rint((np.asarray(p, dtype=np.float64)[:2] - self.origin) / self.resolution).astype(int)
        h, w = self.road_mask.shape
        return bool(0 <= i < w and 0 <= j < h and self.road_mask[j, i])

    def headings(self) -> np.ndarray:
        """Heading (rad) of each centreline point towards the next."""
        d = np.roll(self.centerline, -1, axis=0) - self.centerline
        return np.arctan2(d[:, 1], d[:, 0])

    def color_image(self, grass_dim: float = 2000.0 / 6.0 / 20.0) -> np.ndarray:
        """The map in DSafeCarRacing's colours on the grid (for :class:`~dsafe_env.rendering.EgoCamera`).

        ``grass_dim`` is the size of the grass checker (CarRacing's ``PLAYFIELD / 20``).
        """
        from dsafe_env.rendering import color_map

        return color_map(self.road_mask, self.obstacle_mask, self.origin, self.resolution, grass_dim)

    # ------------------------------------------------------------------- io
    def save(self, path: str | Path) -> None:
        """Write the map (not the photo's pixel labels) to an ``.npz`` file."""
        np.savez_compressed(
            path, road_mask=self.road_mask, obstacle_mask=self.obstacle_mask, origin=np.asarray(self.origin),
            resolution=self.resolution, centerline=self.centerline, half_width=self.half_width,
            obstacles=np.array([o.as_array() for o in self.obstacles]).reshape(-1, 5),
            homography=np.full((3, 3), np.nan) if self.homography is None else self.homography.matrix,
        )

    @classmethod
    def load(cls, path: str | Path) -> TrackMap:
        """Read a map written by :meth:`save`."""
        with np.load(path) as d:
            missing = {"road_mask", "obstacle_mask", "origin", "resolution", "centerline"} - set(d.files)
            if missing:
                raise ValueError(f"{path} is not a TrackMap file: missing {sorted(missing)}")
            h = d["homography"]
            return cls(
                road_mask=d["road_mask"], obstacle_mask=d["obstacle_mask"], origin=tuple(d["origin"]),
                resolution=float(d["resolution"]), centerline=d["centerline"], half_width=float(d["half_width"]),
                obstacles=[Obstacle(*map(float, row)) for row in d["obstacles"]],
                homography=None if np.isnan(h).any() else Homography(h),
            )


# ---------------------------------------------------------------- pieces
def _load_rgb(image: str | Path | np.ndarray) -> np.ndarray:
    if isinstance(image, (str, Path)):
        import imageio.v3 as iio

        path = Path(image)
        if not path.is_file():
            raise ValueError(f"image file {str(path)!r} does not exist")
        image = iio.imread(path)
    a = np.asarray(image)
    if a.ndim != 3 or a.shape[2] not in (3, 4):
        raise ValueError(f"image must be RGB(A) of shape (H, W, 3|4), got {a.shape}")
    if a.dtype != np.uint8:
        raise ValueError(f"image must be uint8, got {a.dtype}")
    if min(a.shape[:2]) < 8:
        raise ValueError(f"image is too small: {a.shape[:2]}")
    return a[..., :3]


def _remove_small(mask: np.ndarray, min_area: int) -> np.ndarray:
    if min_area <= 1 or not mask.any():
        return mask
    lab, n = ndimage.label(mask)
    sizes = np.bincount(lab.ravel(), minlength=n + 1)
    keep = sizes >= min_area
    keep[0] = False
    return keep[lab]


def _disk(r: int) -> np.ndarray:
    y, x = np.mgrid[-r:r + 1, -r:r + 1]
    return x * x + y * y <= r * r


def segment_photo(rgb: np.ndarray, cfg: SegmentationConfig, seeds_px: np.ndarray | None = None) -> PixelSegmentation:
    """Tape, road and obstacle pixels of a photo (module docstring, steps 1-2)."""
    img = rgb.astype(np.float32)
    if cfg.smoothing_sigma > 0:
        img = ndimage.gaussian_filter(img, sigma=(cfg.smoothing_sigma, cfg.smoothing_sigma, 0))
    tape = np.linalg.norm(img - np.asarray(cfg.tape_color, np.float32), axis=-1) < cfg.tape_tolerance
    tape = _remove_small(tape, cfg.min_blob_area)
    if cfg.close_radius > 0:
        r = int(cfg.close_radius)
        # pad so that the closing does not erode tape touching the border
        tape = ndimage.binary_closing(np.pad(tape, r), structure=_disk(r))[r:-r, r:-r]
    obst = np.linalg.norm(img - np.asarray(cfg.obstacle_color, np.float32), axis=-1) < cfg.obstacle_tolerance
    obst = ndimage.binary_fill_holes(_remove_small(obst & ~tape, cfg.min_blob_area))
    if not tape.any():
        raise ValueError(f"no tape pixel found (tape_color {cfg.tape_color}, tolerance {cfg.tape_tolerance}): "
                         f"no drivable region can be delimited; check the colours")
    lab, n = ndimage.label(~tape)
    h, w = tape.shape
    if seeds_px is not None:
        ij = np.rint(seeds_px).astype(np.int64)
        labels = set()
        for (u, v), (fu, fv) in zip(ij, seeds_px, strict=True):
            if not (0 <= u < w and 0 <= v < h):
                raise ValueError(f"seed point maps to pixel ({fu:.1f}, {fv:.1f}), outside the {w}x{h} photo")
            if lab[v, u] == 0:
                raise ValueError(f"seed point at pixel ({fu:.1f}, {fv:.1f}) lies on tape, not on the road")
            labels.add(int(lab[v, u]))
        road = np.isin(lab, sorted(labels))
    else:
        road = lab == _default_road_label(lab, n)
    obst = obst & ndimage.binary_dilation(road)
    road = road | obst
    if not (road & ~obst).any():
        raise ValueError("no drivable region: the enclosed area is covered by obstacles")
    return PixelSegmentation(tape=tape, road=road, obstacles=obst)


def _default_road_label(lab: np.ndarray, n: int) -> int:
    """The largest enclosed region that itself encloses another (a loop), else the largest enclosed one."""
    border = np.unique(np.concatenate([lab[0], lab[-1], lab[:, 0], lab[:, -1]]))
    sizes = np.bincount(lab.ravel(), minlength=n + 1)
    sizes[border] = 0
    sizes[0] = 0
    if sizes.max(initial=0) == 0:
        raise ValueError("no drivable region: no area enclosed by tape (do the tape lines close? "
                         "raise close_radius, or give seed_points)")
    boxes = ndimage.find_objects(lab)
    for k in np.argsort(sizes)[::-1]:
        if sizes[k] < 0.01 * sizes.max():
            break
        region = lab[boxes[k - 1]] == k
        if ndimage.binary_fill_holes(region).sum() > region.sum() + 0.01 * sizes[k]:
            return int(k)
    return int(np.argmax(sizes))


def resample_to_grid(
    mask_px: np.ndarray, homography: Homography, origin: tuple[float, float], resolution: float,
    shape: tuple[int, int],
) -> np.ndarray:
    """Nearest-pixel resampling of a photo mask onto the world grid (cells off the photo are False)."""
    h, w = shape
    xs = origin[0] + resolution * np.arange(w)
    ys = origin[1] + resolution * np.arange(h)
    world = np.stack(np.broadcast_arrays(xs[None, :], ys[:, None]), axis=-1)
    uv = homography.world_to_pixel(world)
    u = np.rint(uv[..., 0]).astype(np.int64)
    v = np.rint(uv[..., 1]).astype(np.int64)
    ph, pw = mask_px.shape
    ok = (u >= 0) & (u < pw) & (v >= 0) & (v < ph)
    out = np.zeros(shape, dtype=bool)
    out[ok] = mask_px[v[ok], u[ok]]
    return out


def extract_centerline(
    road: np.ndarray,
    origin: tuple[float, float],
    resolution: float,
    spacing: float,
    direction: str = "ccw",
    start_point: tuple[float, float] | None = None,
) -> np.ndarray:
    """Mid-line ``(N, 2)`` of a loop-shaped road mask, resampled every ``spacing`` world units.

    The mid-line is where the distances to the outer floor and to the inner
    island are equal. ``direction``: ``"ccw"`` or ``"cw"`` driving order.
    Index 0 is the point nearest ``start_point``, by default the lowest point
    (smallest y). Raises ``ValueError`` if the road is not a loop.
    """
    import contourpy

    if direction not in ("ccw", "cw"):
        raise ValueError(f"direction must be 'ccw' or 'cw', got {direction!r}")
    if not (np.isfinite(spacing) and spacing > 0):
        raise ValueError(f"centerline_spacing must be a positive number, got {spacing!r}")
    # pad by one non-road cell so that the outer floor is connected around the map
    padded = np.pad(road, 1)
    lab, n = ndimage.label(~padded)
    outer_label = lab[0, 0]
    holes = (lab > 0) & (lab != outer_label)
    if not holes.any():
        raise ValueError("the road is not a loop (no inner island): pass its centerline explicitly")
    d_out = ndimage.distance_transform_edt(lab != outer_label)
    d_in = ndimage.distance_transform_edt(~holes)
    lines = contourpy.contour_generator(z=(d_out - d_in)[1:-1, 1:-1]).lines(0.0)
    lines = [ln for ln in lines if len(ln) >= 4]
    if not lines:
        raise ValueError("could not trace the road's mid-line: pass its centerline explicitly")
    ij = max(lines, key=lambda ln: np.linalg.norm(np.diff(ln, axis=0), axis=1).sum())
    pts = np.asarray(origin) + resolution * ij  # contourpy gives (x=column, y=row)
    if np.allclose(pts[0], pts[-1]):
        pts = pts[:-1]
    pts = _resample_loop(pts, spacing)
    area2 = np.sum(pts[:, 0] * np.roll(pts[:, 1], -1) - np.roll(pts[:, 0], -1) * pts[:, 1])
    if (area2 < 0) == (direction == "ccw"):
        pts = pts[::-1]
    if start_point is None:
        k = int(np.lexsort((pts[:, 0], pts[:, 1]))[0])
    else:
        k = int(np.argmin(np.sum((pts - np.asarray(start_point, dtype=np.float64)) ** 2, axis=1)))
    return np.roll(pts, -k, axis=0)


def _resample_loop(pts: np.ndarray, spacing: float) -> np.ndarray:
    closed = np.vstack([pts, pts[:1]])
    seg = np.linalg.norm(np.diff(closed, axis=0), axis=1)
    s = np.concatenate([[0.0], np.cumsum(seg)])
    n = max(int(round(s[-1] / spacing)), 8)
    t = np.arange(n) * s[-1] / n
    return np.stack([np.interp(t, s, closed[:, 0]), np.interp(t, s, closed[:, 1])], axis=1)


def fit_obstacles(obstacle_mask: np.ndarray, origin: tuple[float, float], resolution: float) -> list[Obstacle]:
    """A rectangle per obstacle blob: centroid, principal axis, extents along the axes (plus one cell)."""
    lab, n = ndimage.label(obstacle_mask)
    out = []
    for k in range(1, n + 1):
        jj, ii = np.nonzero(lab == k)
        p = np.asarray(origin) + resolution * np.stack([ii, jj], axis=1).astype(np.float64)
        c = p.mean(axis=0)
        if len(p) >= 3:
            _, _, vt = np.linalg.svd(p - c, full_matrices=False)
            axis = vt[0]
        else:
            axis = np.array([1.0, 0.0])
        heading = float(np.arctan2(axis[1], axis[0]))
        along = (p - c) @ axis
        across = (p - c) @ np.array([-axis[1], axis[0]])
        mid = c + axis * (along.max() + along.min()) / 2 + np.array([-axis[1], axis[0]]) * (
            across.max() + across.min()) / 2
        out.append(Obstacle(float(mid[0]), float(mid[1]), heading,
                            float(np.ptp(along) + resolution), float(np.ptp(across) + resolution)))
    return out
