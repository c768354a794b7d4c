"""Off-nominal starts: standstill poses where an assisted drive's takeover may leave the car.

:func:`off_nominal_starts` draws them on a track seed from a generator seeded by it: at a standstill, heading up to
60° off the road's direction, with the certificate ``V`` at the pose (the signed distance to the nearest obstacle,
grown by the car's half width, or road edge) between 0.5 and 3 world units. Three kinds, mixed evenly:

* ``obstacle``: just before an obstacle on its approach side, in line with the block;
* ``edge``: close to the road's edge;
* ``angled``: anywhere on the road where ``V`` is in range, at 30-60° to the road.

The start-state benchmark drives the copilot from them (:mod:`dsafe_agents.evaluation.start_states`), and ``dsafe
collect --starts off-nominal`` records the expert's recoveries from them for the copilot's data. Only the env's
public contract is used (``track_centerline``, ``track_headings``, ``track_half_width``, ``obstacles``,
``certificate``, the ``start_pose`` reset option).
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np

KINDS = ("obstacle", "edge", "angled")
SDF_RANGE = (0.5, 3.0)  # world units: the certificate V at a start, 0.5-3 units from an obstacle or the road edge
MAX_ANGLE = math.radians(60.0)  # the most a start's heading is off the road's direction
ANGLED_MIN_ANGLE = math.radians(30.0)  # "angled" starts are at least this far off the road's direction
MAX_DRAWS = 2000  # candidate poses drawn for one start before the track is given up as unable to host it
STARTS_STREAM = 7_177  # the starts' generator is default_rng([track seed, this]): apart from the env's own draws


def _road_heading(u: Any, xy: np.ndarray) -> float:
    """The road's direction (radians, the state's convention) at the centreline point nearest ``xy``."""
    k = int(np.argmin(np.linalg.norm(u.track_centerline - xy, axis=1)))
    return float(u.track_headings[k])


def _candidate(u: Any, kind: str, rng: np.random.Generator) -> tuple[np.ndarray, float]:
    """One candidate ``(xy, angle to the road)`` of ``kind`` (module docstring); its ``V`` is not checked yet."""
    lo, hi = SDF_RANGE
    half = float(u.track_half_width)
    angle = rng.uniform(-MAX_ANGLE, MAX_ANGLE)
    if kind == "obstacle":
        ob = u.obstacles[rng.integers(len(u.obstacles))]
        c, s = np.cos(ob.heading), np.sin(ob.heading)
        fwd, left = np.array([c, s]), np.array([-s, c])
        gap = float(u.config["collision_margin"]) + rng.uniform(lo, hi)  # the block's rear face to the car
        return ob.center - (ob.length / 2 + gap) * fwd + rng.uniform(-ob.width / 2, ob.width / 2) * left, angle
    k = rng.integers(len(u.track_centerline))
    h = float(u.track_headings[k])
    left = np.array([-np.sin(h), np.cos(h)])
    if kind == "edge":
        offset = rng.choice([-1.0, 1.0]) * (half - rng.uniform(lo, hi))
    else:
        offset = rng.uniform(-(half - lo), half - lo)
        angle = rng.choice([-1.0, 1.0]) * rng.uniform(ANGLED_MIN_ANGLE, MAX_ANGLE)
    return u.track_centerline[k] + offset * left, angle


def off_nominal_starts(env: Any, track_seed: int, count: int, *, kind_offset: int = 0) -> list[dict[str, Any]]:
    """``count`` standstill starts on ``track_seed`` (module docstring), drawn from ``default_rng([track_seed, ...])``.

    ``env`` is a ``DSafeCarRacing-v0``; it is reset to ``track_seed``. Start ``i`` is of kind
    ``KINDS[(kind_offset + i) % 3]``. Each start: ``track_seed``, ``index``, ``kind``, ``pose = [x, y, theta]``
    (world units, radians), ``sdf`` (``V`` at the pose) and ``angle_deg`` (the heading off the road's direction).
    """
    from dsafe_env.car_racing import wrap_angle

    env.reset(seed=track_seed)
    u = env.unwrapped
    rng = np.random.default_rng([track_seed, STARTS_STREAM])
    starts = []
    for i in range(count):
        kind = KINDS[(kind_offset + i) % len(KINDS)]
        if kind == "obstacle" and not u.obstacles:
            raise ValueError(f"'obstacle' starts need obstacles; track seed {track_seed} has none (num_obstacles=0)")
        for _ in range(MAX_DRAWS):
            xy, angle = _candidate(u, kind, rng)
            v = float(u.certificate.value(xy))
            if SDF_RANGE[0] <= v <= SDF_RANGE[1]:
                break
        else:
            raise RuntimeError(f"no {kind!r} start with V in {SDF_RANGE} on track seed {track_seed} "
                               f"in {MAX_DRAWS} draws")
        road = _road_heading(u, xy)
        theta = float(wrap_angle(road + angle))
        off = float(wrap_angle(theta - road))
        starts.append({"track_seed": int(track_seed), "index": i, "kind": kind,
                       "pose": [float(xy[0]), float(xy[1]), theta], "sdf": v, "angle_deg": math.degrees(off)})
    return starts
