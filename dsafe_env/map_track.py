"""DSafeMapTrack-v0: a kinematic car on a track map built from a top-down photograph.

## Description
The real-world setting of the Diffusion-SAFE paper (Sec. III) as a Gymnasium
environment: the track is a :class:`~dsafe_env.real.track_map.TrackMap`
segmented from a top-down photograph of a taped track (Fig. 3, middle), the
safety certificate is the signed distance field of that map (Fig. 3,
bottom), and the car is the kinematic bicycle of
:mod:`dsafe_env.kinematics` (the agents' surrogate ``F_hat``) with seeded
process noise on its speed and heading rate, stepped at 10 Hz.

Observation, action and info are those of ``DSafeCarRacing-v0``, so that the
shared-autonomy wrapper and the models trained in simulation run on it
unchanged. Without a ``track_map`` argument the map is segmented from the
package's synthetic photograph (:func:`~dsafe_env.real.synthetic.synthetic_track_photo`,
CarRacing-sized: road half width 40/6 units).

## Action space
``Box(-1, 1, (2,), float32)``: ``[a_s, a_v]``; **``a_s = +1`` steers right**
(the heading decreases), ``a_v > 0`` accelerates, ``a_v < 0`` brakes (the
bicycle's ``accel`` and ``brake``). Actions outside ``[-1, 1]`` are clipped;
NaN, infinite, mis-shaped and non-real actions (complex, bool, strings, dicts,
objects) raise ``ValueError`` naming the action.

## Observation space
:func:`dsafe_env.spaces.observation_space`, the very space of ``DSafeCarRacing-v0``
(a policy trained on one loads on the other):
``Dict(image=Box(0, 255, (96, 96, 3), uint8), state=Box(-B, B, (5,), float32))``

* ``image``: the ego-centric patch of :class:`~dsafe_env.rendering.EgoCamera`
  (96x96 pixels of 0.5 world units, the car at row 76 pointing up), drawn
  from the map in DSafeCarRacing's colours: road grey, off-road green,
  obstacles red, the car blue.
* ``state = [x, y, theta, vx, vy]``: world position, heading in ``[-pi, pi)``,
  world-frame velocity. ``B = [1e4, 1e4, pi, 1e4, 1e4]`` is finite and never
  reached: a map must lie within ``+-9000`` units of the origin
  (:data:`~dsafe_env.spaces.MAP_EXTENT_LIMIT`), and the episode ends in the step
  the car leaves it.

## Safety certificate
``env.unwrapped.certificate`` is the :class:`~dsafe_env.certificate.SafetyCertificate`
of the map: the road minus the obstacles grown by ``collision_margin`` (the
car is a point), as in ``DSafeCarRacing-v0``. ``track_centerline`` (driving
order), ``track_headings``, ``track_half_width`` and ``obstacles`` come from
the map.

## Rewards
As CarRacing's: ``+1000/N`` for every centreline point (of ``N``) first
reached, ``-0.5`` per step (CarRacing's ``-0.1`` per 50 Hz frame), ``-100``
and termination when the car leaves the map's grid.

## Info
On every ``reset`` and ``step``: ``sdf`` (``V`` at the car), ``on_road`` and
``off_road`` (the car's centre on the road surface or not), ``collision`` (the
car's centre came within ``collision_margin`` of an obstacle along the step's
path), ``progress`` (fraction of centreline points reached), ``lap_complete``,
``speed`` (world units per second).

## Episode end
Terminates when the lap is complete (``lap_complete_percent`` of the points
reached and the car back within the first 5% of the lap), when the car leaves
the map, on a collision if ``terminate_on_collision``, and after
``terminate_off_road`` consecutive off-road steps if that is set. Truncated
after 1000 steps (100 s) by ``gym.make``. A ``step`` after the episode ended
raises :class:`~dsafe_env.episode.EpisodeEndedError` (a ``RuntimeError``) until
``reset``, as in ``DSafeCarRacing-v0``.

## Arguments
See :class:`DSafeMapTrack`. Unknown ones, and values outside their range,
raise ``ValueError`` naming the argument, its value and the range.
``reset(options={"start_pose": (x, y, theta)})`` starts elsewhere (a pose off
the map raises ``ValueError``); ``options={"start_index": k}`` at centreline
point ``k``; any other key raises ``ValueError`` naming it.

## Rendering
``"rgb_array"`` returns the whole map from above with the car, obstacles and
overlays (:meth:`DSafeMapTrack.set_overlay`); ``"human"`` shows it in a pygame
window with the observation inset. Headless with ``SDL_VIDEODRIVER=dummy``.

## Version history
* v0: first version.
"""

from __future__ import annotations

import functools
import math
from pathlib import Path
from typing import Any

import gymnasium as gym
import numpy as np

from dsafe_env.certificate import SafetyCertificate
from dsafe_env.episode import EpisodeEndedError, episode_ended_message
from dsafe_env.kinematics import CONTROL_PERIOD, BicycleParams, bicycle_step
from dsafe_env.obstacles import Obstacle
from dsafe_env.real.track_map import TrackMap
from dsafe_env.rendering import EgoCamera, Overlay, TopDownView
from dsafe_env.spaces import MAP_EXTENT_LIMIT, STEP_REACH, action_space, observation_space
from dsafe_env.validation import (
    Allowed,
    Flag,
    InstanceOf,
    Interval,
    check_action,
    check_env_kwargs,
    check_reset_options,
)

STEP_PENALTY = 0.5  # CarRacing's 0.1 per 50 Hz frame
LAP_START_FRACTION = 0.05  # the "start line" stretch that closes a lap

_DEFAULTS: dict[str, Any] = dict(
    track_map=None,
    map_seed=0,
    collision_margin=1.2,
    speed_noise=0.3,
    heading_rate_noise=0.05,
    bicycle=None,
    random_start=False,
    start_speed=0.0,
    terminate_on_collision=False,
    terminate_off_road=None,
    lap_complete_percent=0.95,
)

# Upper ends of the argument ranges (CarRacing-sized maps: road half width 6.7 units, top speed
# near 100 units/s).
MAX_SPEED_NOISE = 10.0  # world units / s, a tenth of the top speed per step
MAX_HEADING_RATE_NOISE = math.pi  # rad / s
MAX_START_SPEED = 100.0  # world units / s

KWARG_RANGES: dict[str, Allowed] = dict(
    track_map=InstanceOf((type(None), TrackMap, str, Path), "None, a TrackMap or the path of a saved one"),
    map_seed=Interval(0, integer=True),
    collision_margin=Interval(0.0),  # and at most the map's road half width (checked with the map)
    speed_noise=Interval(0.0, MAX_SPEED_NOISE),
    heading_rate_noise=Interval(0.0, MAX_HEADING_RATE_NOISE),
    bicycle=InstanceOf((type(None), BicycleParams, dict), "None, a BicycleParams or a dict of its fields, dt = 0.1"),
    random_start=Flag(),
    start_speed=Interval(0.0, MAX_START_SPEED),
    terminate_on_collision=Flag(),
    terminate_off_road=Interval(1, integer=True, none_ok=True),
    lap_complete_percent=Interval(0.0, 1.0, low_open=True),
)

# reset(options=...) keys and what they do
RESET_OPTIONS = {
    "start_pose": "(x, y, theta) on the map",
    "start_index": "start at centreline point k",
}


def wrap_angle(a: float | np.ndarray) -> float | np.ndarray:
    """Wrap angles to ``[-pi, pi)``."""
    return (np.asarray(a) + np.pi) % (2 * np.pi) - np.pi


@functools.lru_cache(maxsize=4)
def default_track_map(seed: int = 0) -> TrackMap:
    """The map segmented from the package's synthetic photograph (seeded), at 0.5 units per cell."""
    from dsafe_env.real.synthetic import synthetic_track_photo

    photo = synthetic_track_photo(seed=seed)
    return TrackMap.from_image(photo.image, photo.homography, resolution=0.5)


class DSafeMapTrack(TopDownView, gym.Env):
    """A kinematic car on a photo-derived track map (see the module docstring).

    Every argument has a range (:data:`KWARG_RANGES`); a value outside it raises ``ValueError``
    naming the argument, the value and the range.

    Args:
        render_mode: ``None``, ``"human"`` or ``"rgb_array"``.
        track_map: a :class:`TrackMap`, the path of one saved with :meth:`TrackMap.save`,
            or ``None`` for the synthetic photograph's map; it must lie within +-9000 world units
            of the origin.
        map_seed: seed of the synthetic photograph when ``track_map`` is ``None`` (an integer >= 0).
        collision_margin: the car's half width; obstacles are grown by it (in [0, the map's road half width]).
        speed_noise: std of the speed noise added after each step (world units / s, in [0, 10]).
        heading_rate_noise: std of the heading-rate noise (rad / s, in [0, pi]); the heading
            moves by ``dt`` times a draw.
        bicycle: :class:`BicycleParams` (or a dict of its fields) of the car; its ``dt`` must be 0.1.
        random_start: start at a centreline point drawn from the seed instead of point 0.
        start_speed: initial forward speed (world units / s, in [0, 100]).
        terminate_on_collision: end the episode on the first collision.
        terminate_off_road: end after this many consecutive off-road steps (``None``: never; else an integer >= 1).
        lap_complete_percent: fraction of centreline points a finished lap must have reached, in (0, 1].
    """

    metadata = {"render_modes": ["human", "rgb_array"], "render_fps": round(1 / CONTROL_PERIOD)}

    def __init__(self, render_mode: str | None = None, **kwargs: Any) -> None:
        cfg = check_env_kwargs(
            "DSafeMapTrack", kwargs, _DEFAULTS, render_mode, self.metadata["render_modes"], ranges=KWARG_RANGES
        )
        self.render_mode = render_mode
        self.params = self._validate(cfg)
        self.config = cfg
        self.track_map = self._load_map(cfg)
        self._check_map(self.track_map, cfg)
        self.certificate: SafetyCertificate = self.track_map.build_certificate(float(cfg["collision_margin"]))
        self.track_centerline = self.track_map.centerline.copy()
        self.track_headings = self.track_map.headings()
        self.track_half_width = float(self.track_map.half_width)
        self.obstacles: list[Obstacle] = list(self.track_map.obstacles)
        self.road_mask = self.track_map.road_mask
        self._has_obstacles = bool(self.track_map.obstacle_mask.any())
        self._map_image = self.track_map.color_image()
        self.camera = EgoCamera()
        self.action_space = action_space()
        self.observation_space = observation_space()
        self.overlays: dict[str, Overlay] = {}
        self.render_focus: float | None = None  # half size (world units) of a view around the car; None: whole map
        self._q: np.ndarray | None = None  # bicycle state [x, y, theta, v, delta]
        self._visited = np.zeros(len(self.track_centerline), dtype=bool)
        self._off_road_steps = 0
        self._lap_complete = False
        self._terminated = False
        self.screen = None
        self.clock = None

    @staticmethod
    def _validate(cfg: dict[str, Any]) -> BicycleParams:
        """The car's :class:`BicycleParams` (each argument is in its range already)."""
        b = cfg["bicycle"]
        if b is None:
            params = BicycleParams()
        elif isinstance(b, BicycleParams):
            params = b
        else:
            try:
                params = BicycleParams(**b)
            except TypeError as e:
                raise ValueError(f"bicycle: {e}") from None
        if abs(params.dt - CONTROL_PERIOD) > 1e-9:
            raise ValueError(f"bicycle.dt must be the control period {CONTROL_PERIOD} s, got {params.dt!r}")
        return params

    @staticmethod
    def _check_map(track_map: TrackMap, cfg: dict[str, Any]) -> None:
        """The arguments that depend on the map: the margin within the road, the map within the space's bounds."""
        margin, half = cfg["collision_margin"], float(track_map.half_width)
        if margin > half:
            raise ValueError(f"DSafeMapTrack: collision_margin={margin!r} is out of range; expected a number in "
                             f"[0, {half:g}], the map's road half width")
        x0, x1, y0, y1 = track_map.extent
        reach = max(abs(x0), abs(x1), abs(y0), abs(y1))
        if reach > MAP_EXTENT_LIMIT:
            raise ValueError(
                f"DSafeMapTrack: track_map reaches {reach:g} world units from the origin (extent {track_map.extent}); "
                f"the shared observation space bounds positions at +-{MAP_EXTENT_LIMIT + STEP_REACH:g}, so a map must "
                f"lie within +-{MAP_EXTENT_LIMIT:g}"
            )

    @staticmethod
    def _load_map(cfg: dict[str, Any]) -> TrackMap:
        m = cfg["track_map"]
        if m is None:
            return default_track_map(int(cfg["map_seed"]))
        if isinstance(m, TrackMap):
            return m
        if isinstance(m, (str, Path)):
            if not Path(m).is_file():
                raise ValueError(f"track_map file {str(m)!r} does not exist")
            return TrackMap.load(m)
        raise ValueError(f"track_map must be None, a TrackMap or the path of a saved one, got {type(m).__name__}")

    # ------------------------------------------------------------------ reset
    def reset(self, *, seed: int | None = None, options: dict | None = None):
        options = check_reset_options("DSafeMapTrack", options, RESET_OPTIONS)
        super().reset(seed=seed)
        n = len(self.track_centerline)
        if "start_pose" in options:
            pose = np.asarray(options["start_pose"], dtype=np.float64).reshape(-1)
            if pose.shape != (3,):
                raise ValueError(f"start_pose must be (x, y, theta), got {options['start_pose']!r}")
            self.track_map.check_inside(pose[:2], "start_pose")
            x, y, th = pose
        else:
            if "start_index" in options:
                k = options["start_index"]
                if isinstance(k, bool) or not isinstance(k, (int, np.integer)) or not 0 <= k < n:
                    raise ValueError(f"start_index must be an integer in [0, {n}), got {k!r}")
            elif self.config["random_start"]:
                k = int(self.np_random.integers(n))
            else:
                k = 0
            (x, y), th = self.track_centerline[k], self.track_headings[k]
        self._q = np.array([x, y, float(wrap_angle(th)), float(self.config["start_speed"]), 0.0])
        self._visited[:] = False
        self._visited[self._nearest_index(self._q[:2])] = True
        self._off_road_steps = 0
        self._lap_complete = False
        self._terminated = False
        self.overlays = {}
        clearance = float(self.track_map.obstacle_clearance(self._q[:2]))
        info = self._info(collision=clearance < float(self.config["collision_margin"]))
        if self.render_mode == "human":
            self.render()
        return self._observation(), info

    # ------------------------------------------------------------------- step
    def step(self, action: np.ndarray):
        if self._q is None:
            raise RuntimeError("DSafeMapTrack.step() called before reset(): call env.reset() first")
        if self._terminated:
            raise EpisodeEndedError(episode_ended_message("DSafeMapTrack", "terminated"))
        a = check_action(action)
        start = self._q[:2].copy()
        q = bicycle_step(self._q, a, self.params)
        cfg = self.config
        eps = self.np_random.standard_normal(2)
        q[3] = max(q[3] + float(cfg["speed_noise"]) * eps[0], 0.0)
        q[2] = float(wrap_angle(q[2] + CONTROL_PERIOD * float(cfg["heading_rate_noise"]) * eps[1]))
        self._q = q
        collision = self._path_collides(start, q[:2])
        reward = -STEP_PENALTY
        terminated = False
        if not self.track_map.contains(q[:2]):
            terminated = True
            reward = -100.0
        else:
            k = self._nearest_index(q[:2])
            near = np.linalg.norm(self.track_centerline[k] - q[:2]) <= self.track_half_width
            if near and not self._visited[k]:
                self._visited[k] = True
                reward += 1000.0 / len(self._visited)
            n = len(self._visited)
            if self._visited.mean() >= cfg["lap_complete_percent"] and near and k < LAP_START_FRACTION * n:
                self._lap_complete = True
                terminated = True
        info = self._info(collision=collision)
        self._off_road_steps = self._off_road_steps + 1 if info["off_road"] else 0
        if collision and cfg["terminate_on_collision"]:
            terminated = True
        limit = cfg["terminate_off_road"]
        if limit is not None and self._off_road_steps >= limit:
            terminated = True
        self._terminated = terminated
        obs = self._observation()
        if self.render_mode == "human":
            self.render()
        return obs, float(reward), terminated, False, info

    # ------------------------------------------------------------- internals
    def car_state(self) -> np.ndarray:
        """``[x, y, theta, vx, vy]`` (float64) of the car now."""
        if self._q is None:
            raise RuntimeError("car_state() called before reset()")
        x, y, th, v, _ = self._q
        return np.array([x, y, th, v * math.cos(th), v * math.sin(th)])

    def _nearest_index(self, xy: np.ndarray) -> int:
        return int(np.argmin(np.sum((self.track_centerline - xy) ** 2, axis=1)))

    def _path_collides(self, p0: np.ndarray, p1: np.ndarray) -> bool:
        """Whether the straight path ``p0 -> p1`` comes within ``collision_margin`` of an obstacle."""
        if not self._has_obstacles:
            return False
        n = int(np.ceil(np.linalg.norm(p1 - p0) / self.track_map.resolution)) + 1
        pts = p0 + np.linspace(0.0, 1.0, n + 1)[1:, None] * (p1 - p0)
        clearance = np.asarray(self.track_map.obstacle_clearance(pts))
        return bool(np.min(clearance) < float(self.config["collision_margin"]))

    def _observation(self) -> dict[str, np.ndarray]:
        s = self.car_state()
        cert = self.certificate
        image = self.camera.render(self._map_image, cert.origin, cert.resolution, (s[0], s[1], s[2]))
        return {"image": image, "state": s.astype(np.float32)}

    def _info(self, collision: bool) -> dict[str, Any]:
        s = self.car_state()
        on_road = self.track_map.on_road(s[:2])
        return {
            "sdf": float(self.certificate.value(s[:2])),
            "on_road": on_road,
            "off_road": not on_road,
            "collision": bool(collision),
            "progress": float(self._visited.mean()),
            "lap_complete": self._lap_complete,
            "speed": float(abs(self._q[3])),
        }

    def _can_render(self) -> bool:
        return self._q is not None

    def close(self) -> None:
        if self.screen is not None:
            import pygame

            pygame.display.quit()
            pygame.quit()
            self.screen = None
