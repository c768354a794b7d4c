"""``F_hat``'s error on the recovery manoeuvres the trigger's check counts on, by speed.

Each driver drives ``--seeds`` track seeds; now and then (every 2-6 s) the drive is interrupted by a recovery
manoeuvre of ``trigger.recovery`` (a steering and a longitudinal command drawn from its family, held for its
horizon), sometimes after a sprint at full throttle (the driver's steering, 0.5-2 s) so that fast states are
covered too, and the driver then drives on. Every manoeuvre that starts on the road is rolled out through the
shipped ``F_hat`` from the recorded state, and its lowest certificate value is compared with the one the
simulated car reached. Printed by speed band: the position error after 3 and 15 steps (median) and the
lowest-``V`` error ``F_hat − simulator`` (positive: ``F_hat`` optimistic, the error the check's margin must
cover) over the manoeuvres near the edge (either lowest ``V`` within ``NEAR``, where a margin decides), each
clipped to that band: their number, median, 10th and 90th percentile.

Usage: ``python benchmarks/surrogate_on_manoeuvres.py [--seeds 6] [--seed 60000] [--steps 400]``
"""

from __future__ import annotations

import argparse
import os

os.environ.setdefault("SDL_VIDEODRIVER", "dummy")

import gymnasium as gym  # noqa: E402
import numpy as np  # noqa: E402
import torch  # noqa: E402
from recovery_fidelity import SPEED_BANDS  # noqa: E402
from tqdm import tqdm  # noqa: E402

import dsafe_env  # noqa: E402,F401
from dsafe_agents.controller import SharedAutonomyConfig  # noqa: E402
from dsafe_agents.drivers import make_driver  # noqa: E402
from dsafe_agents.evaluation.trigger_calibration import CALIBRATION_DRIVERS  # noqa: E402
from dsafe_agents.surrogate import BicycleModel  # noqa: E402

DRIVE_STEPS = (20, 60)  # steps the driver drives between manoeuvres (drawn uniformly)
SPRINT_STEPS = (5, 20)  # steps of a sprint at full throttle before a manoeuvre
SPRINT_SHARE = 0.4  # share of the manoeuvres that follow a sprint
NEAR = (-1.0, 3.0)  # world units: lowest V outside this band is as far off or as safe as any margin asks


def manoeuvre_drive(env: gym.Env, driver: str, seed: int, steps: int, family: np.ndarray, rng: np.random.Generator,
                    ) -> list[tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, float]]:
    """One drive with manoeuvres mixed in: per manoeuvre that starts on the road, ``(start state, previous
    command, manoeuvre (T, 2), simulated positions (T, 2), simulated lowest V)``."""
    drv = make_driver(driver)
    obs, info = env.reset(seed=seed)
    drv.reset(env, seed=seed)
    horizon, out, t = family.shape[1], [], 0
    prev = np.zeros(2, np.float32)
    while t < steps:
        for _ in range(int(rng.integers(*DRIVE_STEPS))):
            prev = np.asarray(drv.act(obs, info), np.float32)
            obs, _, term, trunc, info = env.step(prev)
            t += 1
            if term or trunc:
                return out
        if rng.random() < SPRINT_SHARE:
            for _ in range(int(rng.integers(*SPRINT_STEPS))):
                prev = np.array([drv.act(obs, info)[0], 1.0], np.float32)
                obs, _, term, trunc, info = env.step(prev)
                t += 1
                if term or trunc:
                    return out
        start, on_road, plan = obs["state"].copy(), float(info["sdf"]) > 0, family[rng.integers(len(family))]
        positions, low = [], np.inf
        for a in plan:
            obs, _, term, trunc, info = env.step(a)
            positions.append(obs["state"][:2].copy())
            low = min(low, -1.0 if info["collision"] else float(info["sdf"]))
            t += 1
            if term or trunc:
                break
        if on_road and len(positions) == horizon:
            out.append((start, prev.copy(), plan, np.array(positions), low))
        if term or trunc:
            return out
        prev = plan[-1]
    return out


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--drivers", default=",".join(CALIBRATION_DRIVERS), help="comma-separated driver specs")
    p.add_argument("--seeds", type=int, default=6, help="track seeds per driver, from --seed")
    p.add_argument("--seed", type=int, default=60_000, help="first track seed (development seeds)")
    p.add_argument("--steps", type=int, default=400, help="steps per drive (10 Hz)")
    args = p.parse_args()
    if args.seeds < 1 or args.steps < 1:
        p.error(f"--seeds and --steps must be at least 1, got {args.seeds} and {args.steps}")
    torch.set_num_threads(1)
    family = SharedAutonomyConfig().trigger.recovery.manoeuvres().numpy()
    dynamics, rng = BicycleModel.default(), np.random.default_rng(args.seed)
    env = gym.make("DSafeCarRacing-v0", max_episode_steps=args.steps)
    speeds, pos_err, lows = [], [], []
    jobs = [(d, s) for d in args.drivers.split(",") if d for s in range(args.seed, args.seed + args.seeds)]
    for driver, seed in tqdm(jobs, desc="drives"):
        for start, prev, plan, sim, low in manoeuvre_drive(env, driver, seed, args.steps, family, rng):
            with torch.no_grad():
                pred = dynamics.rollout(torch.as_tensor(start), torch.as_tensor(plan), torch.as_tensor(prev))
            pred = pred[..., :2].numpy().astype(np.float64)
            speeds.append(float(np.linalg.norm(start[3:5])))
            pos_err.append(np.linalg.norm(pred - sim, axis=-1))
            lows.append((float(env.unwrapped.certificate.value(pred).min()), low))
    env.close()
    speeds, pos_err, lows = np.array(speeds), np.array(pos_err), np.array(lows).reshape(-1, 2)
    near = ((lows >= NEAR[0]) & (lows <= NEAR[1])).any(axis=1)
    v_err = np.clip(lows[:, 0], *NEAR) - np.clip(lows[:, 1], *NEAR)
    print(f"{len(speeds)} manoeuvres started on the road")
    print("| speed (units/s) | manoeuvres | position error after 3 / 15 steps, median | near the edge | "
          "lowest-V error, median | 10th percentile | 90th percentile |")
    print("|---|---|---|---|---|---|---|")
    for lo, hi in zip(SPEED_BANDS[:-1], SPEED_BANDS[1:], strict=True):
        k = (speeds >= lo) & (speeds < hi)
        if not k.any():
            continue
        q = np.quantile(v_err[k & near], [0.5, 0.1, 0.9]) if (k & near).any() else np.full(3, np.nan)
        print(f"| {lo:g}-{hi:g} | {int(k.sum())} | {np.median(pos_err[k, 2]):.2f} / {np.median(pos_err[k, -1]):.2f} | "
              f"{int((k & near).sum())} | {q[0]:+.2f} | {q[1]:+.2f} | {q[2]:+.2f} |")


if __name__ == "__main__":
    main()
