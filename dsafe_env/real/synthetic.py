"""Synthetic top-down photographs of a taped track, with exact ground truth.

Stands in for the paper's overhead photograph (Sec. III-B, Fig. 3 middle) so
that the map-from-photo pipeline is tested without real photos: a stadium
shaped loop (two straights joined by half circles) bounded by two coloured
tape lines on a textured, unevenly lit floor, obstacle blocks of a marked
colour on the road, four dark fiducial squares (where a lab would put its
AprilTags), a slight perspective (keystone) and pixel noise.

The stadium's centreline is the set of points at distance ``radius`` from a
straight segment of length ``straight_length``, so the distance to it, and
the track's signed distance ``half_width - |d|``, are exact closed forms.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
from scipy.ndimage import gaussian_filter

from dsafe_env.obstacles import Obstacle, place_obstacles
from dsafe_env.real.homography import Homography


@dataclass(frozen=True)
class SyntheticTrackConfig:
    """Geometry and appearance of a synthetic track photograph (world units, pixels, RGB).

    The defaults are CarRacing-sized (road half width 40/6 units, as in
    ``DSafeCarRacing-v0``), so models trained in simulation see familiar scales.
    """

    straight_length: float = 100.0  # length of each straight (world units, >= 0)
    radius: float = 35.0  # radius of the centreline's half circles (> half_width + tape_width)
    half_width: float = 40.0 / 6.0  # road half width, to the inner edge of the tape (> 0)
    tape_width: float = 1.2  # width of each tape line (> 0)
    margin: float = 15.0  # floor visible around the outer tape (world units, > 0)
    pixels_per_unit: float = 4.0  # image pixels per world unit at the photo's centre (> 0)
    keystone: float = 0.04  # perspective: the top edge is this fraction narrower (in [0, 0.5))
    num_obstacles: int = 4  # obstacle blocks on the road (>= 0)
    obstacle_length: float = 4.0  # along the track (> 0)
    obstacle_width: float = 3.0  # across the track (> 0, <= half_width)
    obstacle_spacing: float = 40.0  # minimum arc length between blocks (> 0)
    start_clearance: float = 40.0  # no block within this arc length of the start (>= 0)
    floor_color: tuple[int, int, int] = (188, 172, 146)
    tape_color: tuple[int, int, int] = (35, 80, 200)
    obstacle_color: tuple[int, int, int] = (205, 35, 35)
    texture_std: float = 10.0  # low-frequency floor texture (grey levels, >= 0)
    noise_std: float = 10.0  # per-pixel noise (grey levels, >= 0)
    lighting: float = 0.12  # illumination falls by this fraction across the photo (in [0, 1))

    def __post_init__(self) -> None:
        for name in ("radius", "half_width", "tape_width", "margin", "pixels_per_unit", "obstacle_length",
                     "obstacle_width", "obstacle_spacing"):
            v = getattr(self, name)
            if not (np.isfinite(v) and v > 0):
                raise ValueError(f"SyntheticTrackConfig.{name} must be a positive number, got {v!r}")
        for name in ("straight_length", "start_clearance", "texture_std", "noise_std"):
            v = getattr(self, name)
            if not (np.isfinite(v) and v >= 0):
                raise ValueError(f"SyntheticTrackConfig.{name} must be a non-negative number, got {v!r}")
        if self.radius <= self.half_width + self.tape_width:
            raise ValueError(
                f"SyntheticTrackConfig.radius must exceed half_width + tape_width "
                f"({self.half_width + self.tape_width}) so that the loop has an inner island, got {self.radius!r}"
            )
        if not 0 <= self.keystone < 0.5:
            raise ValueError(f"SyntheticTrackConfig.keystone must be in [0, 0.5), got {self.keystone!r}")
        if not 0 <= self.lighting < 1:
            raise ValueError(f"SyntheticTrackConfig.lighting must be in [0, 1), got {self.lighting!r}")
        if self.obstacle_width > self.half_width:
            raise ValueError(
                f"SyntheticTrackConfig.obstacle_width must be at most half_width ({self.half_width}), "
                f"got {self.obstacle_width!r}"
            )
        if int(self.num_obstacles) != self.num_obstacles or self.num_obstacles < 0:
            raise ValueError(f"SyntheticTrackConfig.num_obstacles must be a non-negative integer, "
                             f"got {self.num_obstacles!r}")


@dataclass
class SyntheticTrackPhoto:
    """A synthetic photograph and its ground truth.

    Attributes:
        image: ``(H, W, 3)`` uint8 photograph (row 0 at the top).
        homography: the exact world-to-pixel map of the photograph.
        road_px: ``(H, W)`` bool, pixel centres on the road surface (between the tapes' inner edges).
        obstacle_px: ``(H, W)`` bool, pixel centres inside an obstacle block.
        centerline: ``(N, 2)`` world points of the centreline, counter-clockwise.
        half_width: road half width (world units).
        obstacles: the blocks, as :class:`~dsafe_env.obstacles.Obstacle`.
        marker_world, marker_pixel: ``(4, 2)`` fiducial centres on the floor and in the photo.
    """

    config: SyntheticTrackConfig
    image: np.ndarray
    homography: Homography
    road_px: np.ndarray
    obstacle_px: np.ndarray
    centerline: np.ndarray
    half_width: float
    obstacles: list[Obstacle] = field(default_factory=list)
    marker_world: np.ndarray = field(default_factory=lambda: np.zeros((4, 2)))
    marker_pixel: np.ndarray = field(default_factory=lambda: np.zeros((4, 2)))

    def centerline_distance(self, p: np.ndarray) -> np.ndarray:
        """Exact unsigned distance from world points ``(..., 2)`` to the centreline."""
        return stadium_centerline_distance(p, self.config.straight_length, self.config.radius)

    def road_sdf(self, p: np.ndarray) -> np.ndarray:
        """Exact signed distance to the road's edge (positive on the road), obstacles ignored."""
        return self.half_width - self.centerline_distance(p)

    def drivable_px(self) -> np.ndarray:
        """Ground-truth drivable pixels: road minus obstacles."""
        return self.road_px & ~self.obstacle_px


def stadium_centerline_distance(p: np.ndarray, straight_length: float, radius: float) -> np.ndarray:
    """Distance from ``(..., 2)`` points to the stadium curve centred at the origin, straights along x."""
    p = np.asarray(p, dtype=np.float64)
    half = straight_length / 2
    cx = np.clip(p[..., 0], -half, half)
    return np.abs(np.hypot(p[..., 0] - cx, p[..., 1]) - radius)


def stadium_centerline(straight_length: float, radius: float, spacing: float) -> tuple[np.ndarray, np.ndarray]:
    """Counter-clockwise centreline points ``(N, 2)`` about ``spacing`` apart and their headings ``(N,)``.

    Starts at the middle of the bottom straight, heading +x.
    """
    half = straight_length / 2
    arc = np.pi * radius
    total = 2 * straight_length + 2 * arc
    n = max(int(round(total / spacing)), 8)
    s = np.arange(n) * total / n
    # arc-length parameterisation: bottom straight (from the middle), right arc, top straight, left arc
    s = (s + half) % total  # shift so that s=0 is the bottom-left end of the bottom straight
    pts = np.empty((n, 2))
    hdg = np.empty(n)
    a = s < straight_length
    pts[a] = np.stack([-half + s[a], np.full(a.sum(), -radius)], axis=1)
    hdg[a] = 0.0
    b = (s >= straight_length) & (s < straight_length + arc)
    phi = -np.pi / 2 + (s[b] - straight_length) / radius
    pts[b] = np.stack([half + radius * np.cos(phi), radius * np.sin(phi)], axis=1)
    hdg[b] = phi + np.pi / 2
    c = (s >= straight_length + arc) & (s < 2 * straight_length + arc)
    pts[c] = np.stack([half - (s[c] - straight_length - arc), np.full(c.sum(), radius)], axis=1)
    hdg[c] = np.pi
    d = s >= 2 * straight_length + arc
    phi = np.pi / 2 + (s[d] - 2 * straight_length - arc) / radius
    pts[d] = np.stack([-half + radius * np.cos(phi), radius * np.sin(phi)], axis=1)
    hdg[d] = phi + np.pi / 2
    return pts, (hdg + np.pi) % (2 * np.pi) - np.pi


def synthetic_track_photo(config: SyntheticTrackConfig | None = None, seed: int = 0) -> SyntheticTrackPhoto:
    """Render a synthetic top-down photograph of a taped loop (module docstring); seeded."""
    cfg = config or SyntheticTrackConfig()
    rng = np.random.default_rng(seed)
    centerline, headings = stadium_centerline(cfg.straight_length, cfg.radius, spacing=1.0)
    obstacles = place_obstacles(rng, centerline, headings, cfg.half_width, int(cfg.num_obstacles),
                                length=cfg.obstacle_length, width=cfg.obstacle_width,
                                start_clearance=cfg.start_clearance, min_spacing=cfg.obstacle_spacing)

    # World rectangle of the photo, and the pixel positions of its corners (keystone perspective).
    outer = cfg.radius + cfg.half_width + cfg.tape_width + cfg.margin
    x0, x1 = -cfg.straight_length / 2 - outer, cfg.straight_length / 2 + outer
    y0, y1 = -outer, outer
    k = cfg.pixels_per_unit
    width, height = int(np.ceil((x1 - x0) * k)), int(np.ceil((y1 - y0) * k))
    squeeze = cfg.keystone * width / 2
    world_corners = np.array([[x0, y0], [x1, y0], [x1, y1], [x0, y1]])
    pixel_corners = np.array([[-0.5, height - 0.5], [width - 0.5, height - 0.5],
                              [width - 0.5 - squeeze, -0.5], [-0.5 + squeeze, -0.5]])
    hom = Homography.from_correspondences(world_corners, pixel_corners)

    vv, uu = np.mgrid[0:height, 0:width].astype(np.float64)
    world = hom.pixel_to_world(np.stack([uu, vv], axis=-1))
    d = stadium_centerline_distance(world, cfg.straight_length, cfg.radius)
    road = d < cfg.half_width
    tape = (d >= cfg.half_width) & (d < cfg.half_width + cfg.tape_width)
    inside_photo = (world[..., 0] >= x0) & (world[..., 0] <= x1) & (world[..., 1] >= y0) & (world[..., 1] <= y1)
    blocks = np.zeros((height, width), dtype=bool)
    for ob in obstacles:
        blocks |= ob.signed_distance(world) < 0

    # Fiducials: dark squares inside the four corners of the floor.
    inset = cfg.margin / 2
    marker_world = np.array([[x0 + inset, y0 + inset], [x1 - inset, y0 + inset],
                             [x1 - inset, y1 - inset], [x0 + inset, y1 - inset]])
    side = min(cfg.margin / 3, 4.0)
    markers = np.zeros((height, width), dtype=bool)
    for m in marker_world:
        markers |= np.max(np.abs(world - m), axis=-1) < side / 2

    img = np.empty((height, width, 3), dtype=np.float64)
    img[...] = cfg.floor_color
    img += cfg.texture_std * _smooth_noise(rng, (height, width), sigma=6.0 * k)[..., None]
    img[tape] = cfg.tape_color
    img[blocks] = cfg.obstacle_color
    img[markers] = (25, 25, 25)
    img[~inside_photo] = (60, 60, 60)
    light = 1.0 - cfg.lighting * (uu / width + vv / height) / 2
    img *= light[..., None]
    img += rng.normal(0.0, cfg.noise_std, img.shape)
    image = np.clip(np.rint(img), 0, 255).astype(np.uint8)
    return SyntheticTrackPhoto(
        config=cfg,
        image=image,
        homography=hom,
        road_px=road & inside_photo,
        obstacle_px=blocks & inside_photo,
        centerline=centerline,
        half_width=float(cfg.half_width),
        obstacles=obstacles,
        marker_world=marker_world,
        marker_pixel=hom.world_to_pixel(marker_world),
    )


def _smooth_noise(rng: np.random.Generator, shape: tuple[int, int], sigma: float) -> np.ndarray:
    """Unit-variance low-frequency noise (the floor's blotches)."""
    n = gaussian_filter(rng.standard_normal(shape), sigma)
    return n / max(float(n.std()), 1e-12)
