"""Decision time per 10 Hz step of the shipped ``SharedAutonomyWrapper``, while the human drives and while assisting.

A scripted human (``human:distracted``) drives the default wrapper (shipped models, default
``SharedAutonomyConfig``); a takeover is requested at ``--takeover-at`` so that every episode has
assisted steps. The time of one wrapper step minus the time of the env's own step (physics and
rendering, which a real car does not spend) is the decision time the 100 ms control period must hold.

Side by side, on the same seeds and interleaved episode by episode: the wrapper as shipped and a peer
(``--peer``): ``looped``, the per-step loop of ``bicycle_step`` for the F_hat rollout with the parameters
tracked by autograd (the project's first implementation), ``unsmoothed``, the guidance without its
smoothness term (``GuidanceConfig.smoothness = 0``, the paper's Eq. 12 alone), or ``eager``, the U-Nets
run eagerly instead of through their jit traces (``SharedAutonomyConfig.jit = False``).

Usage: ``python benchmarks/wrapper_step.py [--episodes 3] [--steps 80] [--takeover-at 20] [--threads 1]
[--plan-candidates 8] [--sampler-steps 10] [--peer looped|unsmoothed|eager]``
"""

from __future__ import annotations

import argparse
import os
import time
from contextlib import contextmanager
from dataclasses import asdict, replace

os.environ.setdefault("SDL_VIDEODRIVER", "dummy")

import gymnasium as gym  # noqa: E402
import numpy as np  # noqa: E402
import torch  # noqa: E402
from replan_latency import looped_rollout  # noqa: E402  (the peer: benchmarks/ is on the path of a script)

import dsafe_agents.surrogate as dynamics_module  # noqa: E402
import dsafe_env  # noqa: E402,F401
from dsafe_agents.drivers import make_driver  # noqa: E402
from dsafe_agents.wrapper import SharedAutonomyConfig, SharedAutonomyWrapper  # noqa: E402
from dsafe_env.kinematics import CONTROL_PERIOD  # noqa: E402

CONTROL_PERIOD_MS = 1000.0 * CONTROL_PERIOD


class TimedEnv(gym.Wrapper):
    """Accumulates the wall time of the env's own ``step``."""

    def __init__(self, env: gym.Env) -> None:
        super().__init__(env)
        self.last_ms = 0.0

    def step(self, action):
        t = time.perf_counter()
        out = self.env.step(action)
        self.last_ms = (time.perf_counter() - t) * 1e3
        return out


@contextmanager
def peer_variant(env: SharedAutonomyWrapper, name: str):
    """``shipped``: as the package runs; ``looped``: the per-step rollout loop with tracked parameters;
    ``unsmoothed``: the guidance without its smoothness term; ``eager``: the U-Nets without their jit traces."""
    if name == "shipped":
        yield
        return
    if name == "eager":
        env.set_jit(False)
        try:
            yield
        finally:  # re-enabled, the traces start empty: set_jit traces them again here, outside the timed steps
            env.set_jit(env.config.jit)
        return
    if name == "unsmoothed":
        shipped_config = env.config
        env.config = replace(shipped_config, guidance=replace(shipped_config.guidance, smoothness=0.0))
        try:
            yield
        finally:
            env.config = shipped_config
        return
    shipped = dynamics_module.bicycle_rollout
    dynamics_module.bicycle_rollout = looped_rollout
    env.dynamics.requires_grad_(True)
    try:
        yield
    finally:
        dynamics_module.bicycle_rollout = shipped
        env.dynamics.requires_grad_(False)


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


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--episodes", type=int, default=3, help="track seeds (from 0) per variant")
    parser.add_argument("--steps", type=int, default=80, help="steps per episode")
    parser.add_argument("--takeover-at", type=int, default=20, help="step at which a takeover is requested")
    parser.add_argument("--threads", type=int, default=1, help="torch threads (1 is fastest on 2 cores)")
    defaults = SharedAutonomyConfig()
    parser.add_argument("--plan-candidates", type=int, default=defaults.plan_candidates,
                        help="copilot candidates per replan (SharedAutonomyConfig.plan_candidates)")
    parser.add_argument("--sampler-steps", type=int, default=defaults.sampler_steps,
                        help="strided reverse steps per plan (SharedAutonomyConfig.sampler_steps)")
    parser.add_argument("--peer", choices=["looped", "unsmoothed", "eager"], default="looped",
                        help="the variant timed beside the shipped wrapper")
    args = parser.parse_args()
    for name in ("episodes", "steps", "threads"):
        if getattr(args, name) < 1:
            parser.error(f"--{name} must be >= 1, got {getattr(args, name)}")
    if not 0 <= args.takeover_at < args.steps:
        parser.error(f"--takeover-at must be in [0, --steps), got {args.takeover_at} with --steps {args.steps}")
    torch.set_num_threads(args.threads)
    assist = SharedAutonomyConfig(plan_candidates=args.plan_candidates, sampler_steps=args.sampler_steps)
    env = SharedAutonomyWrapper(TimedEnv(gym.make("DSafeCarRacing-v0", max_episode_steps=args.steps + 1)),
                                config=assist)
    print(f"config: {vars(args)}, assist {asdict(assist)}")
    variants = ("shipped", args.peer)
    times: dict[str, dict[bool, list[float]]] = {v: {False: [], True: []} for v in variants}
    for v in variants:  # warm-up, not recorded: the first calls of torch and the env are slow
        with peer_variant(env, v):
            episode(env, 10_000, 10, 2)
    for seed in range(args.episodes):
        for v in variants:
            with peer_variant(env, v):
                for active, ms in episode(env, seed, args.steps, args.takeover_at):
                    times[v][active].append(ms)
    medians = {}
    for v in variants:
        print(f"variant: {v}")
        for active, label in ((False, "human drives"), (True, "assisting")):
            ms = np.array(times[v][active])
            if len(ms) == 0:
                print(f"  {label:14s} no steps")
                continue
            medians[v, active] = float(np.median(ms))
            over = 100 * np.mean(ms > CONTROL_PERIOD_MS)
            print(f"  {label:14s} {len(ms):4d} steps  median {np.median(ms):6.1f} ms  "
                  f"p95 {np.percentile(ms, 95):6.1f} ms  max {ms.max():6.1f} ms  "
                  f"over {CONTROL_PERIOD_MS:.0f} ms: {over:5.1f} %")
    if (args.peer, True) in medians and ("shipped", True) in medians:
        ratio = medians[args.peer, True] / medians["shipped", True]
        print(f"assisting, median decision time: {args.peer} / shipped = {ratio:.2f}x")
    env.close()


if __name__ == "__main__":
    main()
