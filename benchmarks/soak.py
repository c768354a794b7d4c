"""A fuzzed soak of SharedAutonomyWrapper: random and adversarial humans, bad inputs, thousands of steps.

The human is, in turn, uniformly random, a bang-bang adversary steering for the nearest edge at full
throttle, and a driver that holds a command for a random time; at random steps the action is replaced by
NaN, inf, out-of-range values, a wrong shape or a non-numeric value. A bad action must be refused with
ValueError before anything is applied (counted as refused); anything else must step. Counted: executed
actions that are non-finite or outside the action space, and exceptions that were not the refusal of a bad
input. The resident memory (RSS) is printed at the start and at the end.

Usage: ``python benchmarks/soak.py [--total-steps 4000] [--max-steps 300] [--seed 0] [--set NAME=VALUE ...]``
"""

from __future__ import annotations

import argparse
import os
import resource
import traceback

os.environ.setdefault("SDL_VIDEODRIVER", "dummy")

import gymnasium as gym  # noqa: E402
import numpy as np  # noqa: E402
import torch  # noqa: E402

import dsafe_env  # noqa: E402,F401
from dsafe_agents.configuration import parse_assignments  # noqa: E402
from dsafe_agents.controller import SharedAutonomyConfig  # noqa: E402
from dsafe_agents.wrapper import SharedAutonomyWrapper  # noqa: E402

BAD_INPUTS = (np.array([np.nan, 0.0]), np.array([0.0, np.inf]), np.array([-np.inf, np.nan]), np.zeros(3),
              "left", {"steer": 1.0}, np.array([1 + 2j, 0.0]), None)
INJECT_RATE = 0.03  # share of steps whose action is replaced by a bad input
OUT_OF_RANGE_RATE = 0.05  # share of steps whose action is scaled far outside [-1, 1] (clipped, not refused)


def rss_mb() -> float:
    """This process's resident memory (MB), from /proc (the peak from getrusage where /proc is absent)."""
    try:
        with open("/proc/self/status") as f:
            for line in f:
                if line.startswith("VmRSS:"):
                    return int(line.split()[1]) / 1024
    except OSError:
        pass
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024


def human_action(kind: str, rng: np.random.Generator, obs: dict, env, held: list) -> np.ndarray:
    """One action of the human of ``kind``."""
    if kind == "random":
        return rng.uniform(-1, 1, 2)
    if kind == "adversary":  # steer towards the nearest edge (down the certificate's gradient), full throttle
        cert = env.unwrapped.certificate
        x, y, th = obs["state"][:3]
        probe = np.array([[x + np.cos(th + a), y + np.sin(th + a)] for a in (0.5, -0.5)])
        left_lower = cert.value(probe[0]) < cert.value(probe[1])
        return np.array([-1.0 if left_lower else 1.0, 1.0])
    if not held or held[1] <= 0:  # a driver that holds a random command for a random time
        held[:] = [rng.uniform(-1, 1, 2), int(rng.integers(1, 30))]
    held[1] -= 1
    return held[0]


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--total-steps", type=int, default=4000, help="wrapper steps in all")
    p.add_argument("--max-steps", type=int, default=300, help="steps of an episode before the next reset")
    p.add_argument("--seed", type=int, default=0, help="seed of the fuzzing and the tracks")
    p.add_argument("--set", dest="overrides", action="append", default=[], metavar="NAME=VALUE",
                   help="shared-autonomy configuration overrides")
    args = p.parse_args(argv)
    if args.total_steps < 1 or args.max_steps < 1:
        p.error(f"--total-steps and --max-steps must be >= 1, got {args.total_steps} and {args.max_steps}")
    torch.set_num_threads(1)
    cfg = SharedAutonomyConfig().override(parse_assignments(args.overrides))
    env = SharedAutonomyWrapper(gym.make("DSafeCarRacing-v0", max_episode_steps=args.max_steps), config=cfg)
    space = env.action_space
    rng = np.random.default_rng(args.seed)
    kinds = ("random", "adversary", "holder")
    start_rss = rss_mb()
    counts = dict(steps=0, refused=0, clipped=0, bad_actions=0, unexpected=0, episodes=0, takeovers=0, fallbacks=0)
    obs, info = env.reset(seed=args.seed)
    kind, held = kinds[0], []
    while counts["steps"] < args.total_steps:
        action = human_action(kind, rng, obs, env, held)
        if rng.random() < INJECT_RATE:
            bad = BAD_INPUTS[int(rng.integers(len(BAD_INPUTS)))]
            try:
                env.step(bad)
                counts["unexpected"] += 1  # a bad input that stepped
            except (ValueError, TypeError):
                counts["refused"] += 1
            except Exception:  # noqa: BLE001  (anything else is what the soak counts)
                counts["unexpected"] += 1
                traceback.print_exc()
            continue
        if rng.random() < OUT_OF_RANGE_RATE:
            action = action * 1e6
            counts["clipped"] += 1
        try:
            obs, _, term, trunc, info = env.step(action)
        except Exception:  # noqa: BLE001
            counts["unexpected"] += 1
            traceback.print_exc()
            obs, info = env.reset(seed=int(rng.integers(1 << 30)))
            continue
        counts["steps"] += 1
        a = info["executed_action"]
        counts["bad_actions"] += int(not (np.all(np.isfinite(a)) and space.contains(np.asarray(a, space.dtype))))
        counts["takeovers"] += int(info["assist"]["triggered"])
        counts["fallbacks"] += int(info["assist"]["fallback"] is not None)
        if term or trunc:
            counts["episodes"] += 1
            kind = kinds[counts["episodes"] % len(kinds)]
            obs, info = env.reset(seed=int(rng.integers(1 << 30)))
    print(f"config: {cfg.to_dict()}")
    print(f"{counts['steps']} steps over {counts['episodes']} finished episodes ({', '.join(kinds)} humans in turn)")
    print(f"bad inputs refused with ValueError/TypeError: {counts['refused']}; out-of-range actions clipped: "
          f"{counts['clipped']}")
    print(f"non-finite or out-of-space executed actions: {counts['bad_actions']}")
    print(f"unexpected exceptions: {counts['unexpected']}")
    print(f"takeovers: {counts['takeovers']}, steps with a fallback: {counts['fallbacks']}")
    print(f"RSS: {start_rss:.0f} MB at the start, {rss_mb():.0f} MB at the end")
    return 0 if counts["bad_actions"] == 0 and counts["unexpected"] == 0 else 1


if __name__ == "__main__":
    raise SystemExit(main())
