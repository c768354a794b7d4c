"""DSafeCarRacing-v0: Gymnasium's CarRacing with obstacles, a 10 Hz control period,
a ``Dict(image, state)`` observation and a signed-distance safety certificate.

## Description
The simulation of the Diffusion-SAFE paper (Sec. II-B): CarRacing's procedural
track generator and Box2D car dynamics, unchanged, with rectangular obstacles
on the road and a map-based safety certificate ``V`` (Sec. II-F). The car is
driven with a two-dimensional action at 10 Hz; every ``step`` runs the Box2D
physics for five 50 Hz substeps and renders the observation once.

## Action space
``Box(-1, 1, (2,), float32)``: ``[a_s, a_v]``.

* ``a_s`` steering. **Sign: as in CarRacing, ``a_s = +1`` steers right
  (clockwise, the heading decreases), ``a_s = -1`` steers left.**
* ``a_v`` one longitudinal command: ``a_v > 0`` is throttle (``gas = a_v``),
  ``a_v < 0`` is braking (``brake = brake_scale * |a_v|``, default 0.8 so that
  a full brake does not lock the wheels, as in CarRacing's own keyboard play).

Actions outside ``[-1, 1]`` are clipped; NaN, infinite, mis-shaped and non-real
actions (complex, bool, strings, dicts, objects) raise ``ValueError`` naming the action.

## Observation space
:func:`dsafe_env.spaces.observation_space`, shared with ``DSafeMapTrack-v0`` so that a
policy trained on one loads on the other:
``Dict(image=Box(0, 255, (96, 96, 3), uint8), state=Box(-STATE_BOUND, STATE_BOUND, (5,), float32))``

(``STATE_BOUND = [1e4, 1e4, pi, 1e4, 1e4]``: finite bounds the state never
reaches, rather than infinite ones, so that Gymnasium's env checker has
nothing to warn about.)

* ``image``: an ego-centric top-down patch, 96x96 pixels of 0.5 world units,
  the car near the bottom (row 76) pointing up; road grey, grass green,
  obstacles red, the car blue.
* ``state = [x, y, theta, vx, vy]`` in the world frame. ``theta`` is the
  heading of the car's forward axis in radians, in ``[-pi, pi)`` (CarRacing's
  hull angle plus pi/2), ``(vx, vy)`` the world-frame velocity.

## Safety certificate
``env.unwrapped.certificate`` is a :class:`~dsafe_env.certificate.SafetyCertificate`:
the signed distance (world units) to the edge of the drivable surface, the
track minus the obstacles, positive on the road, zero on its edge, negative on
grass and inside obstacles. The car is treated as a point: obstacles enter the
certificate grown by ``collision_margin`` (the car's half width), so that
``V(p) > 0`` exactly when the car's centre is on the road and the car does not
touch an obstacle. It is rebuilt at every ``reset`` on a grid over the track's
bounding box plus ``sdf_margin``.

``env.unwrapped.track_centerline`` (``(N, 2)``, driving order) and
``env.unwrapped.track_half_width`` describe the road; ``env.unwrapped.obstacles``
lists the :class:`~dsafe_env.obstacles.Obstacle` blocks.

## Rewards
CarRacing's: ``+1000/N`` for every new track tile visited (``N`` tiles), ``-0.1``
per 50 Hz physics frame (so ``-0.5`` per step), ``-100`` and termination when
the car leaves the playfield. Obstacles and grass add no reward term.

## Info
On every ``reset`` and ``step``: ``sdf`` (``V`` at the car), ``on_road`` and
``off_road`` (the car's centre on / off the road surface), ``collision`` (the
car touched an obstacle during this step, checked at every physics substep),
``progress`` (fraction of tiles visited), ``lap_complete``, ``speed``
(world units per second).

## Episode end
Terminates when the lap is complete, when the car leaves the playfield, on a
collision if ``terminate_on_collision``, and after ``terminate_off_road``
consecutive off-road steps if that is set. Truncated after 1000 steps (100 s)
by ``gym.make``. A ``step`` after the episode ended raises
:class:`~dsafe_env.episode.EpisodeEndedError` (a ``RuntimeError``) until ``reset``: the env
itself refuses it after ``terminated``, and ``gym.make``'s
:class:`~dsafe_env.episode.EpisodeGuard` after either ``terminated`` or ``truncated``.

## Arguments
See :class:`DSafeCarRacing`. All pass through ``gym.make``; unknown ones, and values outside
their range, raise ``ValueError`` naming the argument, its value and the range.

## Reset options
``reset(seed=s, options={"start_pose": [x, y, theta]})`` puts the car at standstill at that pose (world
units; ``theta`` the heading of the observation's state) instead of on the start line; ``x`` and ``y``
must lie inside the playfield (``|x|, |y| <= PLAYFIELD``, CarRacing's 333.3), else ``ValueError``
naming the value. The track and the obstacles are still a function of the seed alone: the car is
placed after they are built, and a reset without options starts the car on the start line.
Any other key raises ``ValueError`` naming it and listing :data:`RESET_OPTIONS`.

## Rendering
``"rgb_array"`` returns the whole track from above (north up) with the car,
the obstacles and any overlays set with :meth:`DSafeCarRacing.set_overlay`
(``env.unwrapped.render_focus = 40.0`` shows a 80x80-unit view around the car instead);
``"human"`` shows the same in a pygame window with the observation inset.
Both work headless when the caller sets ``SDL_VIDEODRIVER=dummy``.

## Version history
* v0: first version (Gymnasium 1.x CarRacing track and car dynamics).
"""

from __future__ import annotations

import math
from typing import Any

import gymnasium as gym
import numpy as np
from gymnasium.envs.box2d.car_dynamics import SIZE as CAR_SIZE
from gymnasium.envs.box2d.car_dynamics import WHEELPOS, Car
from gymnasium.envs.box2d.car_racing import (
    FPS,
    GRASS_DIM,
    PLAYFIELD,
    TRACK_WIDTH,
    CarRacing,
    FrictionDetector,
)

from dsafe_env.certificate import SafetyCertificate
from dsafe_env.episode import EpisodeEndedError, episode_ended_message
from dsafe_env.kinematics import CONTROL_PERIOD
from dsafe_env.obstacles import Obstacle, place_obstacles
from dsafe_env.raster import fill_triangles, quads_to_triangles
from dsafe_env.rendering import EgoCamera, Overlay, TopDownView, color_map
from dsafe_env.spaces import action_space, observation_space
from dsafe_env.validation import (
    Allowed,
    Flag,
    Interval,
    check_action,
    check_env_kwargs,
    check_reset_options,
    check_start_pose,
)

SUBSTEPS = round(CONTROL_PERIOD * FPS)  # CarRacing's 50 Hz physics frames per step
MAX_TRACK_TRIES = 100

# Upper ends of the argument ranges. CarRacing's laps are about 800-1300 world units long, with one
# centreline point every 3.5 units; the road is 2 * TRACK_WIDTH = 13.3 units wide.
MAX_OBSTACLES = 100  # one block every ~10 units of the lap, closer than the road is wide
MAX_OBSTACLE_LENGTH = 40.0  # three road widths
MAX_OBSTACLE_SPACING = 500.0  # beyond it, no two blocks fit on a lap
MAX_START_CLEARANCE = 300.0  # keeps 1.5x this off a lap's obstacles, and some lap left to place them on
MAX_SDF_RESOLUTION = 2.0  # at least ~7 cells across the road
MAX_SDF_MARGIN = 100.0
# Memory budget of the certificate's grid: the reset's peak is ~50 bytes per cell (two EDTs with
# their index arrays, the masks and the colour map), so 2**24 cells is ~0.8 GB and ~3 s per reset.
MAX_SDF_CELLS = 2**24
# The grid covers the track's bounding box plus sdf_margin; CarRacing's tracks lie inside its
# playfield, so no grid is wider than this plus twice the margin (world units).
SDF_SPAN = 2 * (PLAYFIELD + TRACK_WIDTH)

_DEFAULTS: dict[str, Any] = dict(
    num_obstacles=6,
    obstacle_length=4.0,
    obstacle_width=3.0,
    obstacle_spacing=40.0,
    start_clearance=60.0,
    collision_margin=1.2,
    sdf_resolution=0.5,
    sdf_margin=20.0,
    terminate_on_collision=False,
    terminate_off_road=None,
    lap_complete_percent=0.95,
    brake_scale=0.8,
)

KWARG_RANGES: dict[str, Allowed] = dict(
    num_obstacles=Interval(0, MAX_OBSTACLES, integer=True),
    obstacle_length=Interval(0.0, MAX_OBSTACLE_LENGTH, low_open=True),
    obstacle_width=Interval(0.0, TRACK_WIDTH, low_open=True),  # a drivable gap remains beside a block
    obstacle_spacing=Interval(0.0, MAX_OBSTACLE_SPACING, low_open=True),
    start_clearance=Interval(0.0, MAX_START_CLEARANCE),
    collision_margin=Interval(0.0, TRACK_WIDTH),  # the car is no wider than the road
    sdf_resolution=Interval(0.0, MAX_SDF_RESOLUTION, low_open=True),
    sdf_margin=Interval(0.0, MAX_SDF_MARGIN, low_open=True),
    terminate_on_collision=Flag(),
    terminate_off_road=Interval(1, integer=True, none_ok=True),
    lap_complete_percent=Interval(0.0, 1.0, low_open=True),
    brake_scale=Interval(0.0, 1.0, low_open=True),
)


def min_sdf_resolution(sdf_margin: float) -> float:
    """The finest ``sdf_resolution`` whose grid fits :data:`MAX_SDF_CELLS` at this ``sdf_margin``."""
    return (SDF_SPAN + 2 * sdf_margin) / (math.isqrt(MAX_SDF_CELLS) - 4)


# reset(options=...) keys and what they do; the seed alone decides the track and the obstacles
RESET_OPTIONS: dict[str, str] = {
    "start_pose": "[x, y, theta]: start at standstill at this pose (world units, the state's heading) "
                  "instead of on the start line; x and y inside the playfield",
}
HULL_TO_HEADING = np.pi / 2  # the state's heading theta is CarRacing's Box2D hull angle plus this


def sdf_cell_bound(sdf_resolution: float, sdf_margin: float) -> int:
    """The most cells the certificate's grid can have on any CarRacing track (see :data:`SDF_SPAN`)."""
    side = math.ceil((SDF_SPAN + 2 * sdf_margin) / sdf_resolution) + 3  # + the rounding of both ends
    return side * side


def wrap_angle(a: float | np.ndarray) -> float | np.ndarray:
    """Wrap angles to ``[-pi, pi)``."""
    return (np.asarray(a) + np.pi) % (2 * np.pi) - np.pi


class DSafeCarRacing(TopDownView, CarRacing):
    """CarRacing with obstacles and a safety certificate (see the module docstring).

    Every argument has a range (:data:`KWARG_RANGES`); a value outside it raises ``ValueError``
    naming the argument, the value and the range, before anything is built.

    Args:
        render_mode: ``None``, ``"human"`` or ``"rgb_array"``.
        num_obstacles: obstacles per episode, an integer in [0, 100], placed from the seed. Exact:
            ``reset`` raises ``ValueError`` if the spacing and the clearance leave room for fewer on the track.
        obstacle_length: block size along the track (world units, in (0, 40]).
        obstacle_width: block size across the track (in (0, 6.667], at most the road's half width).
        obstacle_spacing: minimum arc length between two obstacles (in (0, 500]).
        start_clearance: no obstacle within this arc length of the start (in [0, 300]).
        collision_margin: the car's half width; a collision is the car's centre
            closer than this to a block (in [0, 6.667]).
        sdf_resolution: certificate grid cell size (world units, in (0, 2]); the grid's worst-case
            cell count must stay within :data:`MAX_SDF_CELLS` (at ``sdf_margin = 20``:
            ``sdf_resolution >= 0.176``).
        sdf_margin: grid margin around the track's bounding box (in (0, 100], and >= 2 cells).
        terminate_on_collision: end the episode on the first collision.
        terminate_off_road: end after this many consecutive off-road steps (``None``: never; else an integer >= 1).
        lap_complete_percent: fraction of tiles a finished lap must have visited, in (0, 1].
        brake_scale: braking strength of ``a_v = -1``, in (0, 1].
    """

    metadata = {"render_modes": ["human", "rgb_array"], "render_fps": round(1 / CONTROL_PERIOD)}

    def __init__(self, render_mode: str | None = None, **kwargs: Any) -> None:
        cfg = check_env_kwargs(
            "DSafeCarRacing", kwargs, _DEFAULTS, render_mode, self.metadata["render_modes"], ranges=KWARG_RANGES
        )
        self._validate(cfg)
        self.config = cfg
        super().__init__(render_mode=render_mode, lap_complete_percent=cfg["lap_complete_percent"])
        gym.utils.EzPickle.__init__(self, render_mode, **kwargs)
        self.action_space = action_space()
        self.observation_space = observation_space()
        self.camera = EgoCamera()
        self.certificate: SafetyCertificate | None = None
        self.track_centerline = np.zeros((0, 2))
        self.track_headings = np.zeros((0,))
        self.track_half_width = float(TRACK_WIDTH)
        self.obstacles: list[Obstacle] = []
        self.overlays: dict[str, Overlay] = {}
        self.render_focus: float | None = None  # half size (world units) of a view around the car; None: whole map
        self.road_mask: np.ndarray | None = None
        self._map_image: np.ndarray | None = None
        self._obstacle_arr = np.zeros((0, 5))
        self._off_road_steps = 0
        self._lap_complete = False
        self._terminated = False

    @staticmethod
    def _validate(cfg: dict[str, Any]) -> None:
        """The checks that involve more than one argument (each is in its range already)."""
        res, margin = float(cfg["sdf_resolution"]), float(cfg["sdf_margin"])
        if margin < 2 * res:
            raise ValueError(f"DSafeCarRacing: sdf_margin={cfg['sdf_margin']!r} is out of range; expected at least "
                             f"two cells, 2 * sdf_resolution = {2 * res:g}")
        cells = sdf_cell_bound(res, margin)
        if cells > MAX_SDF_CELLS:
            finest = math.ceil(min_sdf_resolution(margin) * 1e3) / 1e3
            raise ValueError(
                f"DSafeCarRacing: sdf_resolution={cfg['sdf_resolution']!r} with sdf_margin={cfg['sdf_margin']!r} "
                f"gives a certificate grid of up to {cells:,} cells, over the limit MAX_SDF_CELLS = {MAX_SDF_CELLS:,} "
                f"(~50 bytes per cell at reset); use sdf_resolution >= {finest:g}"
            )

    # ------------------------------------------------------------------ reset
    def reset(self, *, seed: int | None = None, options: dict | None = None):
        options = check_reset_options("DSafeCarRacing", options, RESET_OPTIONS)
        pose = None
        if "start_pose" in options:  # checked before anything is torn down: a bad pose leaves the env as it was
            pose = check_start_pose("DSafeCarRacing", options["start_pose"], PLAYFIELD)
        gym.Env.reset(self, seed=seed)
        self.certificate = None  # until this reset succeeds: step() and render() refuse a half-built episode
        self._destroy()
        self.world.contactListener_bug_workaround = FrictionDetector(self, self.lap_complete_percent)
        self.world.contactListener = self.world.contactListener_bug_workaround
        self.reward = 0.0
        self.prev_reward = 0.0
        self.tile_visited_count = 0
        self.t = 0.0
        self.new_lap = False
        self.road_poly = []
        self._off_road_steps = 0
        self._lap_complete = False
        self._terminated = False
        # CarRacing's generator fails now and then; each retry draws from the
        # same seeded generator, so the track is still a function of the seed.
        for _ in range(MAX_TRACK_TRIES):
            try:
                if self._create_track():
                    break
            except AssertionError:
                pass
        else:
            raise RuntimeError(f"CarRacing failed to generate a track in {MAX_TRACK_TRIES} tries (seed {seed})")
        track = np.asarray(self.track, dtype=np.float64)
        self.track_centerline = track[:, 2:4].copy()
        self.track_headings = np.asarray(wrap_angle(track[:, 1] + HULL_TO_HEADING))
        try:
            self._place_obstacles(seed)
            self._build_maps(track)
        except ValueError:
            self._drop_track()
            raise
        self._place_car(pose)
        self.overlays = {}
        obs = self._observation()
        info = self._info(collision=self._obstacle_clearance(self._car_xy()) < self.config["collision_margin"])
        if self.render_mode == "human":
            self.render()
        return obs, info

    def _place_car(self, pose: np.ndarray | None) -> None:
        """The car at standstill on the start line (``None``) or at ``pose = [x, y, theta]``.

        CarRacing's ``Car`` takes the Box2D angle (``theta - pi/2``) but places its wheels unrotated, which
        the joints then snap into place, turning the car, at any angle far from the start line's. At a
        ``pose`` the wheels are put where the joints hold them; the start line keeps CarRacing's own car.
        """
        if pose is None:
            self.car = Car(self.world, *self.track[0][1:4])
            return
        x, y, theta = (float(v) for v in pose)
        angle = theta - HULL_TO_HEADING
        self.car = Car(self.world, angle, x, y)
        for wheel, (wx, wy) in zip(self.car.wheels, WHEELPOS, strict=True):
            wheel.position = self.car.hull.GetWorldPoint((wx * CAR_SIZE, wy * CAR_SIZE))
            wheel.angle = angle

    def _place_obstacles(self, seed: int | None) -> None:
        """Exactly ``num_obstacles`` blocks from the episode's generator; ValueError if fewer fit."""
        cfg = self.config
        self.obstacles = place_obstacles(
            self.np_random,
            self.track_centerline,
            self.track_headings,
            self.track_half_width,
            int(cfg["num_obstacles"]),
            length=float(cfg["obstacle_length"]),
            width=float(cfg["obstacle_width"]),
            start_clearance=float(cfg["start_clearance"]),
            min_spacing=float(cfg["obstacle_spacing"]),
        )
        self._obstacle_arr = np.array([o.as_array() for o in self.obstacles]).reshape(-1, 5)
        if len(self.obstacles) == cfg["num_obstacles"]:
            return
        seg = np.linalg.norm(np.diff(self.track_centerline, axis=0, append=self.track_centerline[:1]), axis=1)
        raise ValueError(
            f"DSafeCarRacing: num_obstacles={cfg['num_obstacles']!r} is more than fit on this track (seed {seed}): "
            f"only {len(self.obstacles)} fit on its {seg.sum():.0f}-unit lap, obstacle_spacing="
            f"{cfg['obstacle_spacing']!r} apart, with start_clearance={cfg['start_clearance']!r} kept free; "
            f"lower num_obstacles, obstacle_spacing or start_clearance"
        )

    def _drop_track(self) -> None:
        """Undo a reset that failed after building the track: the env is as before its first reset."""
        for body in self.road:
            self.world.DestroyBody(body)
        self.road = []
        self.car = None  # _destroy already destroyed the previous episode's car
        self.certificate = None

    def _road_quads(self, track: np.ndarray) -> np.ndarray:
        """CarRacing's road tiles as ``(N, 4, 2)`` quads (same corners as its ``_create_track``)."""
        beta1, x1, y1 = track[:, 1], track[:, 2], track[:, 3]
        beta2, x2, y2 = np.roll(beta1, 1), np.roll(x1, 1), np.roll(y1, 1)
        w = TRACK_WIDTH
        c1 = np.stack([x1 - w * np.cos(beta1), y1 - w * np.sin(beta1)], -1)
        c2 = np.stack([x1 + w * np.cos(beta1), y1 + w * np.sin(beta1)], -1)
        c3 = np.stack([x2 + w * np.cos(beta2), y2 + w * np.sin(beta2)], -1)
        c4 = np.stack([x2 - w * np.cos(beta2), y2 - w * np.sin(beta2)], -1)
        return np.stack([c1, c2, c3, c4], axis=1)

    def _rasterise(self, track: np.ndarray):
        """Road, obstacle blocks and grown blocks as boolean masks on the certificate's grid."""
        res = float(self.config["sdf_resolution"])
        margin = float(self.config["sdf_margin"])
        quads = self._road_quads(track)
        lo = np.floor((quads.reshape(-1, 2).min(0) - margin) / res) * res
        hi = np.ceil((quads.reshape(-1, 2).max(0) + margin) / res) * res
        shape = (int(round((hi[1] - lo[1]) / res)) + 1, int(round((hi[0] - lo[0]) / res)) + 1)
        if shape[0] * shape[1] > MAX_SDF_CELLS:  # a track outside the playfield: sdf_cell_bound did not hold
            raise ValueError(
                f"DSafeCarRacing: sdf_resolution={self.config['sdf_resolution']!r} gives this track a certificate "
                f"grid of {shape[0] * shape[1]:,} cells, over the limit MAX_SDF_CELLS = {MAX_SDF_CELLS:,}"
            )
        origin = (float(lo[0]), float(lo[1]))
        road = np.zeros(shape, dtype=bool)
        fill_triangles(road, quads_to_triangles(quads), origin, res)
        blocks = np.zeros(shape, dtype=bool)
        grown = np.zeros(shape, dtype=bool)
        m = float(self.config["collision_margin"])
        for ob in self.obstacles:
            fill_triangles(blocks, quads_to_triangles(ob.corners()[None]), origin, res)
            # grown block: the exact rounded rectangle {p : d(p, block) < margin}
            r = max(ob.length, ob.width) / 2 + m + res
            i0 = max(int((ob.x - r - origin[0]) / res), 0)
            i1 = min(int((ob.x + r - origin[0]) / res) + 2, shape[1])
            j0 = max(int((ob.y - r - origin[1]) / res), 0)
            j1 = min(int((ob.y + r - origin[1]) / res) + 2, shape[0])
            xs = origin[0] + res * np.arange(i0, i1)
            ys = origin[1] + res * np.arange(j0, j1)
            pts = np.stack(np.broadcast_arrays(xs[None, :], ys[:, None]), axis=-1)
            grown[j0:j1, i0:i1] |= ob.signed_distance(pts) < m
        grown |= blocks
        return origin, road, blocks, grown

    def _build_maps(self, track: np.ndarray) -> None:
        """Rasterise road and obstacles; build the certificate and the colour map."""
        res = float(self.config["sdf_resolution"])
        origin, road, blocks, grown = self._rasterise(track)
        self.road_mask = road
        self.certificate = SafetyCertificate.from_mask(
            road & ~grown, origin, res, outside_value=-float(self.config["sdf_margin"])
        )
        self._map_image = color_map(road, blocks, origin, res, GRASS_DIM)

    # ------------------------------------------------------------------- step
    def step(self, action: np.ndarray):
        if self.car is None or self.certificate is None:
            raise RuntimeError("DSafeCarRacing.step() called before reset(): call env.reset() first")
        if self._terminated:
            raise EpisodeEndedError(episode_ended_message("DSafeCarRacing", "terminated"))
        a = check_action(action)
        steer, lon = float(a[0]), float(a[1])
        gas, brake = max(lon, 0.0), max(-lon, 0.0) * float(self.config["brake_scale"])
        margin = float(self.config["collision_margin"])
        collision = False
        terminated = False
        left_playfield = False
        dt = 1.0 / FPS
        for _ in range(SUBSTEPS):
            self.car.steer(-steer)
            self.car.gas(gas)
            self.car.brake(brake)
            self.car.step(dt)
            self.world.Step(dt, 6 * 30, 2 * 30)
            self.t += dt
            self.reward -= 0.1
            xy = self._car_xy()
            collision |= bool(self._obstacle_clearance(xy) < margin)
            if abs(xy[0]) > PLAYFIELD or abs(xy[1]) > PLAYFIELD:
                left_playfield = True
                break
        self.car.fuel_spent = 0.0
        step_reward = self.reward - self.prev_reward
        self.prev_reward = self.reward
        if self.tile_visited_count == len(self.track) or self.new_lap:
            self._lap_complete = True
            terminated = True
        if left_playfield:
            terminated = True
            step_reward = -100.0
        info = self._info(collision=collision)
        self._off_road_steps = self._off_road_steps + 1 if info["off_road"] else 0
        if collision and self.config["terminate_on_collision"]:
            terminated = True
        limit = self.config["terminate_off_road"]
        if limit is not None and self._off_road_steps >= limit:
            terminated = True
        self._terminated = terminated
        obs = self._observation()
        if self.render_mode == "human":
            self.render()
        return obs, float(step_reward), terminated, False, info

    # ------------------------------------------------------------- internals
    def _car_xy(self) -> np.ndarray:
        p = self.car.hull.position
        return np.array([p[0], p[1]])

    def car_state(self) -> np.ndarray:
        """``[x, y, theta, vx, vy]`` (float64) of the car now."""
        hull = self.car.hull
        v = hull.linearVelocity
        return np.array(
            [hull.position[0], hull.position[1], float(wrap_angle(hull.angle + HULL_TO_HEADING)), v[0], v[1]]
        )

    def _obstacle_clearance(self, xy: np.ndarray) -> float:
        """Exact distance from ``xy`` to the nearest obstacle block (negative inside, inf if none)."""
        o = self._obstacle_arr
        if len(o) == 0:
            return math.inf
        c, s = np.cos(o[:, 2]), np.sin(o[:, 2])
        dx, dy = xy[0] - o[:, 0], xy[1] - o[:, 1]
        lx = np.abs(c * dx + s * dy) - o[:, 3] / 2
        ly = np.abs(-s * dx + c * dy) - o[:, 4] / 2
        d = np.hypot(np.maximum(lx, 0), np.maximum(ly, 0)) + np.minimum(np.maximum(lx, ly), 0)
        return float(d.min())

    def _on_road_surface(self, xy: np.ndarray) -> bool:
        cert = self.certificate
        i, j = np.rint(cert.world_to_grid(xy)).astype(int)
        h, w = self.road_mask.shape
        return bool(0 <= i < w and 0 <= j < h and self.road_mask[j, i])

    def _observation(self) -> dict[str, np.ndarray]:
        s = self.car_state()
        cert = self.certificate
        image = self.camera.render(self._map_image, cert.origin, cert.resolution, (s[0], s[1], s[2]))
        return {"image": image, "state": s.astype(np.float32)}

    def _info(self, collision: bool) -> dict[str, Any]:
        s = self.car_state()
        on_road = self._on_road_surface(s[:2])
        return {
            "sdf": float(self.certificate.value(s[:2])),
            "on_road": on_road,
            "off_road": not on_road,
            "collision": bool(collision),
            "progress": self.tile_visited_count / max(len(self.track), 1),
            "lap_complete": self._lap_complete,
            "speed": float(np.hypot(s[3], s[4])),
        }
