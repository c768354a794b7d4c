"""Decision time per 10 Hz step of the shipped ``SharedAutonomyWrapper``, while the human drives and while assisting.

A scripted human (``human:distracted``) drives the default wrapper (shipped models, default
``SharedAutonomyConfig``, or that config with ``--set`` overrides); a takeover is requested at
``--takeover-at`` so that every episode has assisted steps. The time of one wrapper step minus the time
of the env's own step (physics and rendering, which a real car does not spend) is the decision time the
100 ms control period must hold. Torch runs on one thread (the fastest setting on a 2-core machine).

Side by side, on the same seeds and interleaved episode by episode: the wrapper as configured (its
U-Nets through their jit traces, ``runtime.jit``) and the eager peer (``--peer eager``: the same wrapper
with the U-Nets run eagerly, ``SharedAutonomyController.set_jit(False)``). Printed per variant and phase
(human drives, assisting): steps, median, p95 and max decision time and the share of steps over the
control period; then the peer / configured ratio of the medians and of the p95 of each phase.

Usage: ``python benchmarks/wrapper_step.py [--episodes 3] [--steps 80] [--takeover-at 20] [--peer eager]
[--set selection.candidates=4] [--set sampler.steps=5]``
"""

from __future__ import annotations

import argparse
import os
import time
from collections.abc import Iterator
from contextlib import contextmanager

os.environ.setdefault("SDL_VIDEODRIVER", "dummy")

import gymnasium as gym  # noqa: E402
import numpy as np  # noqa: E402
import torch  # noqa: E402

import dsafe_env  # noqa: E402,F401
from dsafe_agents.configuration import parse_assignments  # noqa: E402
from dsafe_agents.controller import SharedAutonomyConfig  # noqa: E402
from dsafe_agents.drivers import make_driver  # noqa: E402
from dsafe_agents.wrapper import SharedAutonomyWrapper  # noqa: E402
from dsafe_env.kinematics import CONTROL_PERIOD  # noqa: E402

CONTROL_PERIOD_MS = 1000.0 * CONTROL_PERIOD
TORCH_THREADS = 1  # the fastest setting on the project's 2-core machines
WARM_UP_SEED = 10_000  # a track outside the timed seeds 0 .. episodes - 1
WARM_UP_STEPS, WARM_UP_TAKEOVER = 10, 2
CONFIGURED = "configured"
PHASES = ((False, "human drives"), (True, "assisting"))


class TimedEnv(gym.Wrapper):
    """Records the wall time of the env's own last ``step``."""

    def __init__(self, env: gym.Env) -> None:
        super().__init__(env)
        self.last_ms = 0.0

    def step(self, action):
        t = time.perf_counter()
        out = self.env.step(action)
        self.last_ms = (time.perf_counter() - t) * 1e3
        return out


@contextmanager
def variant(env: SharedAutonomyWrapper, name: str) -> Iterator[None]:
    """``configured``: the wrapper as built; ``eager``: its U-Nets without their jit traces."""
    if name == CONFIGURED:
        yield
        return
    env.controller.set_jit(False)
    try:
        yield
    finally:  # re-enabled, the traces start empty: set_jit traces them again here, outside the timed steps
        env.controller.set_jit(env.config.runtime.jit)


def episode(env: SharedAutonomyWrapper, seed: int, steps: int, takeover_at: int) -> list[tuple[bool, float]]:
    """``(assisting, decision ms)`` per step."""
    driver = make_driver("human:distracted")
    obs, info = env.reset(seed=seed)
    driver.reset(env, seed=seed)
    out = []
    for t in range(steps):
        if t == takeover_at:
            env.request_takeover()
        action = driver.act(obs, info)
        start = time.perf_counter()
        obs, _, term, trunc, info = env.step(action)
        total = (time.perf_counter() - start) * 1e3
        out.append((bool(info["assist"]["active"]), total - env.env.last_ms))
        if term or trunc:
            break
    return out


def summarise(times: dict[str, dict[bool, list[float]]], peer: str) -> None:
    """Per variant and phase: count, median, p95, max, share over the control period; then peer / configured."""
    stats: dict[tuple[str, bool], tuple[float, float]] = {}
    for v, by_phase in times.items():
        print(f"variant: {v}")
        for active, label in PHASES:
            ms = np.array(by_phase[active])
            if len(ms) == 0:
                print(f"  {label:14s} no steps")
                continue
            stats[v, active] = (float(np.median(ms)), float(np.percentile(ms, 95)))
            over = 100 * np.mean(ms > CONTROL_PERIOD_MS)
            print(f"  {label:14s} {len(ms):4d} steps  median {stats[v, active][0]:6.1f} ms  "
                  f"p95 {stats[v, active][1]:6.1f} ms  max {ms.max():6.1f} ms  "
                  f"over {CONTROL_PERIOD_MS:.0f} ms: {over:5.1f} %")
    for active, label in PHASES:
        if (peer, active) in stats and (CONFIGURED, active) in stats:
            (pm, pp), (cm, cp) = stats[peer, active], stats[CONFIGURED, active]
            print(f"{label}, {peer} / {CONFIGURED}: median {pm / cm:.2f}x, p95 {pp / cp:.2f}x")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--episodes", type=int, default=3, help="track seeds (from 0) per variant")
    parser.add_argument("--steps", type=int, default=80, help="steps per episode")
    parser.add_argument("--takeover-at", type=int, default=20, help="step at which a takeover is requested")
    parser.add_argument("--peer", choices=["eager"], default="eager",
                        help="the variant timed beside the configured wrapper (eager: U-Nets without jit)")
    parser.add_argument("--set", action="append", default=[], metavar="NAME=VALUE", dest="overrides",
                        help="override a SharedAutonomyConfig field by its dotted name, e.g. --set "
                             "selection.candidates=4 (repeatable)")
    args = parser.parse_args()
    for name in ("episodes", "steps"):
        if getattr(args, name) < 1:
            parser.error(f"--{name} must be >= 1, got {getattr(args, name)}")
    if not 0 <= args.takeover_at < args.steps:
        parser.error(f"--takeover-at must be in [0, --steps), got {args.takeover_at} with --steps {args.steps}")
    try:
        assist = SharedAutonomyConfig().override(parse_assignments(args.overrides))
    except ValueError as e:
        parser.error(str(e))
    if not assist.runtime.jit:
        parser.error("the eager peer is timed against the jit-traced wrapper: leave runtime.jit on")
    torch.set_num_threads(TORCH_THREADS)
    env = SharedAutonomyWrapper(TimedEnv(gym.make("DSafeCarRacing-v0", max_episode_steps=args.steps + 1)),
                                config=assist)
    print(f"config: {vars(args)}, torch threads {TORCH_THREADS}, assist {assist.to_dict()}")
    variants = (CONFIGURED, args.peer)
    times: dict[str, dict[bool, list[float]]] = {v: {False: [], True: []} for v in variants}
    for v in variants:  # warm-up, not recorded: the first calls of torch and the env are slow
        with variant(env, v):
            episode(env, WARM_UP_SEED, WARM_UP_STEPS, WARM_UP_TAKEOVER)
    for seed in range(args.episodes):
        for v in variants:
            with variant(env, v):
                for active, ms in episode(env, seed, args.steps, args.takeover_at):
                    times[v][active].append(ms)
    summarise(times, args.peer)
    env.close()


if __name__ == "__main__":
    main()
