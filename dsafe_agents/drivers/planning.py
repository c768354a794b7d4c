"""Path planning on the static map: an obstacle-avoiding lateral-offset path, its speed profile, pure pursuit.

Shared by :class:`~dsafe_agents.drivers.expert.ExpertDriver` and the
:class:`~dsafe_agents.drivers.human.HumanDriver` models, which degrade it.
The path is the centreline resampled every ``spacing`` world units and shifted
sideways by an offset ``d(s)`` that passes each obstacle on the side with more
room (the middle of the wider gap between the grown block and the road edge),
blended in and out with raised-cosine ramps. The speed profile follows the
path's curvature (``v = sqrt(a_lat / |kappa|)``) and is limited backwards by a
braking deceleration so the car slows before a bend, not in it.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from dsafe_agents.drivers.base import StaticMap

WHEELBASE = 3.24  # CarRacing's car: front axle at +80, rear at -82 (x SIZE=0.02) hull units
MAX_WHEEL_ANGLE = 0.4  # rad: CarRacing's steering joint limit; a_s is the wheel-angle target in rad, saturating here


@dataclass
class PlanConfig:
    """How the path around the obstacles and its speed profile are built.

    Attributes:
        spacing: resampling step of the path (world units, > 0).
        hold: the avoidance offset is held this far before and after a block (world units, >= 0).
        ramp: length of the raised-cosine ramp into and out of the offset (world units, > 0).
        extra_margin: clearance kept from the grown block and the road edge on top of the certificate's (>= 0).
        avoid_obstacles: plan around the obstacles (``False``: follow the centreline).
        lateral_accel: lateral acceleration the speed profile allows in bends (units/s^2, > 0).
        brake_decel: deceleration the speed profile allows before a bend (units/s^2, > 0).
        max_speed: speed on straights (units/s, > 0).
        min_speed: lowest speed the profile asks for (units/s, 0 < min_speed <= max_speed).
        obstacle_speed: speed cap while passing an obstacle (units/s, > 0).
    """

    spacing: float = 1.0
    hold: float = 6.0
    ramp: float = 22.0
    extra_margin: float = 0.3
    avoid_obstacles: bool = True
    lateral_accel: float = 28.0
    brake_decel: float = 14.0
    max_speed: float = 48.0
    min_speed: float = 14.0
    obstacle_speed: float = 32.0

    def __post_init__(self) -> None:
        for name in ("spacing", "ramp", "lateral_accel", "brake_decel", "max_speed", "min_speed", "obstacle_speed"):
            v = getattr(self, name)
            if not np.isfinite(v) or v <= 0:
                raise ValueError(f"PlanConfig.{name} must be a positive number, got {v!r}")
        for name in ("hold", "extra_margin"):
            v = getattr(self, name)
            if not np.isfinite(v) or v < 0:
                raise ValueError(f"PlanConfig.{name} must be a non-negative number, got {v!r}")
        if self.min_speed > self.max_speed:
            raise ValueError(f"PlanConfig.min_speed ({self.min_speed}) must be at most max_speed ({self.max_speed})")


def resample_loop(points: np.ndarray, spacing: float) -> tuple[np.ndarray, np.ndarray]:
    """Resample a closed polyline every ``spacing`` units.

    Returns ``(points (K, 2), arc length of the input points (N,))``.
    """
    seg = np.linalg.norm(np.diff(points, axis=0, append=points[:1]), axis=1)
    s = np.concatenate([[0.0], np.cumsum(seg)])
    total = s[-1]
    k = max(int(round(total / spacing)), 8)
    q = np.linspace(0.0, total, k, endpoint=False)
    closed = np.vstack([points, points[:1]])
    out = np.stack([np.interp(q, s, closed[:, 0]), np.interp(q, s, closed[:, 1])], axis=1)
    return out, s[:-1]


def loop_tangents(points: np.ndarray) -> np.ndarray:
    """Unit tangents of a closed polyline by central differences."""
    t = np.roll(points, -1, axis=0) - np.roll(points, 1, axis=0)
    return t / np.maximum(np.linalg.norm(t, axis=1, keepdims=True), 1e-9)


def loop_curvature(points: np.ndarray, spacing: float, smooth: int = 3) -> np.ndarray:
    """Signed curvature (left positive) of a closed, evenly spaced polyline, box-smoothed over ``2*smooth+1`` points."""
    t = loop_tangents(points)
    ang = np.arctan2(t[:, 1], t[:, 0])
    dang = (np.roll(ang, -1) - np.roll(ang, 1) + np.pi) % (2 * np.pi) - np.pi
    kappa = dang / (2 * spacing)
    if smooth > 0:
        w = 2 * smooth + 1
        kappa = np.convolve(np.concatenate([kappa[-smooth:], kappa, kappa[:smooth]]), np.ones(w) / w, mode="valid")
    return kappa


def avoidance_offsets(
    base: np.ndarray, normals: np.ndarray, smap: StaticMap, cfg: PlanConfig, react_distance: np.ndarray | None = None
) -> tuple[np.ndarray, np.ndarray]:
    """Lateral offset ``d`` (left positive) at each base point that passes every obstacle on its roomier side.

    Returns ``(d (K,), obstacle arc positions (M,))``. ``react_distance``
    (``(M,)``, ``inf`` for a normal reaction) is the arc distance before each
    block where the swerve starts at the latest: a late reaction to it, with a
    short, sharp ramp (at least 2 units).
    """
    k = len(base)
    d = np.zeros(k)
    wsum = np.zeros(k)
    s = np.arange(k) * cfg.spacing
    total = k * cfg.spacing
    s_obs = np.zeros(len(smap.obstacles))
    if not cfg.avoid_obstacles:
        return d, s_obs
    hw = smap.half_width
    candidates = np.linspace(-hw, hw, 4 * int(np.ceil(hw)) + 1)[1:-1]
    for n, (ox, oy, _h, length, width) in enumerate(smap.obstacles):
        j = int(np.argmin(np.sum((base - [ox, oy]) ** 2, axis=1)))
        s_obs[n] = s[j]
        ds = (s - s[j] + total / 2) % total - total / 2  # signed arc distance to the block
        # the offset whose line past the block keeps the most clearance (min V over the block's span):
        # the middle of the roomier gap, measured on the certificate, so a block turned in a bend counts
        span = np.nonzero(np.abs(ds) <= max(length, width) / 2 + smap.collision_margin + cfg.extra_margin)[0]
        pts = base[span][None] + candidates[:, None, None] * normals[span][None]
        clearance = smap.certificate.value(pts).min(axis=1)
        target = float(candidates[int(np.argmax(clearance))])
        plateau = length / 2 + cfg.hold
        late = np.inf if react_distance is None else float(react_distance[n])
        ramp_in = cfg.ramp if not np.isfinite(late) else max(min(cfg.ramp, late - plateau), 2.0)
        w = np.zeros(k)
        w[np.abs(ds) <= plateau] = 1.0
        before = (ds < -plateau) & (ds >= -plateau - ramp_in)
        w[before] = 0.5 * (1 + np.cos(np.pi * (-ds[before] - plateau) / ramp_in))
        after = (ds > plateau) & (ds <= plateau + cfg.ramp)
        w[after] = 0.5 * (1 + np.cos(np.pi * (ds[after] - plateau) / cfg.ramp))
        d += w * target
        wsum += w
    d /= np.maximum(wsum, 1.0)
    return d, s_obs


def speed_profile(kappa: np.ndarray, near_obstacle: np.ndarray, cfg: PlanConfig) -> np.ndarray:
    """Speed at each path point: ``sqrt(a_lat / |kappa|)``, capped near obstacles, then limited by braking."""
    v = np.sqrt(cfg.lateral_accel / np.maximum(np.abs(kappa), 1e-6))
    v = np.clip(v, cfg.min_speed, cfg.max_speed)
    v[near_obstacle] = np.minimum(v[near_obstacle], cfg.obstacle_speed)
    k = len(v)
    for _ in range(2):  # a closed loop: two backward sweeps settle the wrap-around
        for i in range(k - 1, -1, -1):
            nxt = v[(i + 1) % k]
            v[i] = min(v[i], np.sqrt(nxt * nxt + 2 * cfg.brake_decel * cfg.spacing))
    return v


class Plan:
    """A planned path (``points``, ``speed``) on one episode's static map, with nearest-point tracking."""

    def __init__(self, smap: StaticMap, cfg: PlanConfig, react_distance: np.ndarray | None = None) -> None:
        self.cfg = cfg
        base, _ = resample_loop(smap.centerline, cfg.spacing)
        t = loop_tangents(base)
        normals = np.stack([-t[:, 1], t[:, 0]], axis=1)
        d, s_obs = avoidance_offsets(base, normals, smap, cfg, react_distance)
        self.base = base
        self.normals = normals
        self.offsets = d
        self.points = base + d[:, None] * normals
        self.obstacle_s = s_obs
        kappa = loop_curvature(self.points, cfg.spacing)
        self.kappa = kappa
        self.speed = speed_profile(kappa, np.abs(d) > 0.5, cfg)
        self._index: int | None = None
        self.distance = 0.0
        self.lost_distance = 2.0 * smap.half_width

    def __len__(self) -> int:
        return len(self.points)

    def locate(self, xy: np.ndarray) -> int:
        """Index of the path point nearest ``xy``, searched near the previous one.

        The search is global on the first call and whenever the car is farther
        from the path than the road is wide (lost, e.g. after a spin on the grass).
        ``self.distance`` is then the car's distance to that point.
        """
        k = len(self.points)
        i = None
        if self._index is not None:
            span = int(40 / self.cfg.spacing)
            idx = (self._index + np.arange(-span // 4, span)) % k
            d2 = np.sum((self.points[idx] - xy) ** 2, axis=1)
            j = int(np.argmin(d2))
            if d2[j] <= self.lost_distance**2:
                i = int(idx[j])
        if i is None:
            i = int(np.argmin(np.sum((self.points - xy) ** 2, axis=1)))
        self.distance = float(np.linalg.norm(self.points[i] - xy))
        self._index = i
        return i

    def point_ahead(self, i: int, distance: float) -> np.ndarray:
        return self.points[(i + int(round(distance / self.cfg.spacing))) % len(self.points)]

    def speed_ahead(self, i: int, distance: float) -> float:
        n = max(int(round(distance / self.cfg.spacing)), 1)
        return float(np.min(self.speed[(i + np.arange(n)) % len(self.points)]))


def pure_pursuit(state: np.ndarray, target: np.ndarray) -> float:
    """Steering command ``a_s`` (+ right) that puts the front wheels on the arc through ``target``."""
    x, y, theta = float(state[0]), float(state[1]), float(state[2])
    dx, dy = target[0] - x, target[1] - y
    fwd = np.cos(theta) * dx + np.sin(theta) * dy
    left = -np.sin(theta) * dx + np.cos(theta) * dy
    ld2 = max(fwd * fwd + left * left, 1e-6)
    delta = np.arctan(2.0 * WHEELBASE * left / ld2)  # curvature 2*y/L^2 times wheelbase
    return float(-delta)
