"""Simulated seconds per wall second: DSafeCarRacing-v0 against CarRacing-v3, and the SDF build cost.

Both envs are driven side by side in one run with the same seeded random
actions (CarRacing-v3's 3-D action from the same [steer, longitudinal]).
Usage: ``python benchmarks/env_speed.py [--seconds 60] [--resets 20]``
"""

from __future__ import annotations

import argparse
import os
import platform
import time

os.environ.setdefault("SDL_VIDEODRIVER", "dummy")

import gymnasium as gym  # noqa: E402
import numpy as np  # noqa: E402

import dsafe_env  # noqa: E402,F401
from dsafe_env.car_racing import CONTROL_PERIOD, DSafeCarRacing  # noqa: E402


def sim_rate(env_id: str, sim_seconds: float, dt: float, to_action, seed: int) -> tuple[float, int]:
    """Simulated seconds per wall second over ``sim_seconds`` of simulated driving (resets included)."""
    env = gym.make(env_id)
    rng = np.random.default_rng(seed)
    env.reset(seed=seed)
    steps = int(round(sim_seconds / dt))
    start = time.perf_counter()
    for _ in range(steps):
        a = rng.uniform([-1.0, -0.2], [1.0, 1.0])
        _, _, term, trunc, _ = env.step(to_action(a))
        if term or trunc:
            env.reset()
    wall = time.perf_counter() - start
    env.close()
    return sim_seconds / wall, steps


def to_car_racing(a: np.ndarray) -> np.ndarray:
    return np.array([a[0], max(a[1], 0.0), max(-a[1], 0.0) * 0.8], dtype=np.float32)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--seconds", type=float, default=60.0, help="simulated seconds per env")
    parser.add_argument("--resets", type=int, default=20, help="resets timed for the SDF build cost")
    parser.add_argument("--seed", type=int, default=0)
    args = parser.parse_args()
    print(f"config: {vars(args)}  machine: {platform.processor() or platform.machine()}, {os.cpu_count()} cores")

    as_f32 = lambda a: a.astype(np.float32)  # noqa: E731
    ours, n_ours = sim_rate("DSafeCarRacing-v0", args.seconds, CONTROL_PERIOD, as_f32, args.seed)
    base, n_base = sim_rate("CarRacing-v3", args.seconds, 1 / 50, to_car_racing, args.seed)
    print(f"DSafeCarRacing-v0 : {ours:8.1f} simulated s / wall s  ({n_ours} steps at 10 Hz)")
    print(f"CarRacing-v3      : {base:8.1f} simulated s / wall s  ({n_base} steps at 50 Hz)")
    print(f"ratio             : {ours / base:8.1f} x   (goal >= 5x)")

    env = DSafeCarRacing()
    from dsafe_env.certificate import SafetyCertificate

    raster, sdf, reset = [], [], []
    for s in range(args.resets):
        t = time.perf_counter()
        env.reset(seed=1000 + s)
        reset.append(time.perf_counter() - t)
        track = np.asarray(env.track, dtype=np.float64)
        t = time.perf_counter()
        origin, road, _, grown = env._rasterise(track)
        t1 = time.perf_counter()
        SafetyCertificate.from_mask(road & ~grown, origin, env.certificate.resolution)
        t2 = time.perf_counter()
        raster.append(t1 - t)
        sdf.append(t2 - t1)
    build = np.add(raster, sdf)
    ms = lambda xs: f"median {1e3 * np.median(xs):6.1f} ms, p95 {1e3 * np.percentile(xs, 95):6.1f} ms"  # noqa: E731
    h, w = env.certificate.shape
    print(f"grid {h}x{w} cells at {env.certificate.resolution} units/cell, {args.resets} tracks")
    print(f"rasterise road + obstacles : {ms(raster)}")
    print(f"signed distance (2 EDTs)   : {ms(sdf)}")
    print(f"SDF build (the two above)  : {ms(build)}   (goal < 50 ms)")
    print(f"whole reset (Box2D track, obstacles, SDF, colour map): {ms(reset)}")


if __name__ == "__main__":
    main()
