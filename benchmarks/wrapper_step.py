"""Decision time per 10 Hz step of ``SharedAutonomyWrapper``, while the human drives and while assisting.

A scripted human (``human:distracted``) drives the wrapper with the shipped models; a takeover is requested
at ``--takeover-at`` so that every episode has assisted steps. The time of one wrapper step minus the time
of the env's own step (physics and rendering, which a real car does not spend) is the decision time the
100 ms control period must hold. Torch runs on one thread.

Side by side, on the same seeds and interleaved episode by episode, one wrapper per variant (each the
shipped config with the variant's overrides, then ``--set``):

* ``shipped``: the shipped configuration (the recoverability trigger; while the human drives, the alert's
  ``alert.samples`` evaluator samples; the U-Nets on onnxruntime; while ρ < 1 the handover's human plan from
  ``selection.intent_samples`` samples of the evaluator's 2-step student, ``models.evaluator=evaluator_student.pt``;
  the guidance's rollout, adjoint and certificate as compiled loops);
* ``no_alert``: the shipped configuration without the alert (``alert.enabled=false``: no evaluator call while
  the human drives);
* ``teachers``: the teachers' 10-step path: the evaluator teacher on its 10-step chain, 15 samples for the
  human plan, the U-Nets on torch jit traces (``models.evaluator=evaluator.pt``, ``runtime.backend=jit``,
  ``selection.intent_samples=15``);
* ``free_steering``: plans and recovery manoeuvres whose steering may jump (``trigger.recovery.steer_rate=null``);
* ``torch_jit``: the shipped configuration with the U-Nets on their torch jit traces (``runtime.backend=jit``);
* ``risk_trigger``: the paper's risk trigger on the shipped models (``trigger.kind=risk``: 15 evaluator
  samples at every replan);
* ``eager``: the U-Nets run eagerly by torch (``runtime.backend=eager``);
* ``paper_chain``: the teachers, the risk trigger with the paper's full K-step DDPM chain (``sampler.kind=ddpm``)
  and the paper's guidance (``GuidanceConfig.paper()``, no hinge: ``margin.hinge=null``).

Printed per variant and phase: steps, median, p95 and max decision time and the share of steps over the
control period; then each variant's median and p95 over the shipped one's.

Usage: ``python benchmarks/wrapper_step.py [--episodes 3] [--max-steps 80] [--takeover-at 20]
[--variants shipped,no_alert,free_steering,teachers,torch_jit,risk_trigger,eager,paper_chain]
[--set selection.candidates=4]``
"""

from __future__ import annotations

import argparse
import os
import time
from dataclasses import asdict

os.environ.setdefault("SDL_VIDEODRIVER", "dummy")

import gymnasium as gym  # noqa: E402
import numpy as np  # noqa: E402
import torch  # noqa: E402

import dsafe_env  # noqa: E402,F401
from dsafe_agents.configuration import parse_assignments  # noqa: E402
from dsafe_agents.controller import SharedAutonomyConfig  # noqa: E402
from dsafe_agents.drivers import make_driver  # noqa: E402
from dsafe_agents.guidance import GuidanceConfig  # noqa: E402
from dsafe_agents.wrapper import SharedAutonomyWrapper  # noqa: E402
from dsafe_env.kinematics import CONTROL_PERIOD  # noqa: E402

CONTROL_PERIOD_MS = 1000.0 * CONTROL_PERIOD
TORCH_THREADS = 1  # the fastest setting on the project's 2-core machines
WARM_UP_SEED = 10_000  # a track outside the timed seeds 0 .. episodes - 1
WARM_UP_STEPS, WARM_UP_TAKEOVER = 10, 2
SHIPPED = "shipped"
PAPER_GUIDANCE = {**{f"guidance.{name}": value for name, value in asdict(GuidanceConfig.paper()).items()},
                  "margin.hinge": None}
TEACHERS = {"models.evaluator": "evaluator.pt", "models.copilot": "copilot.pt"}
VARIANTS: dict[str, dict[str, object]] = {
    SHIPPED: {},
    "no_alert": {"alert.enabled": False},
    "free_steering": {"trigger.recovery.steer_rate": None},
    "teachers": {**TEACHERS, "runtime.backend": "jit", "selection.intent_samples": 15},
    "torch_jit": {"runtime.backend": "jit"},
    "risk_trigger": {"trigger.kind": "risk"},
    "eager": {"runtime.backend": "eager"},
    "paper_chain": {**TEACHERS, "trigger.kind": "risk", "sampler.kind": "ddpm", **PAPER_GUIDANCE},
}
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


def summarise(times: dict[str, dict[bool, list[float]]]) -> None:
    """Per variant and phase: count, median, p95, max, share over the control period; then variant / shipped."""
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
    for v in times:
        for active, label in PHASES:
            if v != SHIPPED and (v, active) in stats and (SHIPPED, active) in stats:
                (pm, pp), (cm, cp) = stats[v, active], stats[SHIPPED, active]
                print(f"{label}, {v} / {SHIPPED}: median {pm / cm:.2f}x, p95 {pp / cp:.2f}x")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--episodes", type=int, default=3, help="track seeds (from 0) per variant")
    parser.add_argument("--max-steps", type=int, default=80, help="steps per episode")
    parser.add_argument("--takeover-at", type=int, default=20, help="step at which a takeover is requested")
    parser.add_argument("--variants", default=",".join(VARIANTS),
                        help=f"comma-separated variants timed beside each other, of {', '.join(VARIANTS)}")
    parser.add_argument("--set", action="append", default=[], metavar="NAME=VALUE", dest="overrides",
                        help="override a SharedAutonomyConfig field of every variant by its dotted name, e.g. "
                             "--set selection.candidates=4 (repeatable)")
    args = parser.parse_args()
    for name in ("episodes", "max_steps"):
        if getattr(args, name) < 1:
            parser.error(f"--{name.replace('_', '-')} must be >= 1, got {getattr(args, name)}")
    if not 0 <= args.takeover_at < args.max_steps:
        parser.error(f"--takeover-at must be in [0, --max-steps), got {args.takeover_at} with --max-steps "
                     f"{args.max_steps}")
    names = [v for v in args.variants.split(",") if v]
    unknown = [v for v in names if v not in VARIANTS]
    if unknown or not names:
        parser.error(f"--variants must name some of {', '.join(VARIANTS)}, got {args.variants!r}")
    try:
        extra = parse_assignments(args.overrides)
        configs = {v: SharedAutonomyConfig().override({**VARIANTS[v], **extra}) for v in names}
    except ValueError as e:
        parser.error(str(e))
    torch.set_num_threads(TORCH_THREADS)
    # each variant its own copy of the models: jit traces are state of a model object
    envs = {v: SharedAutonomyWrapper(TimedEnv(gym.make("DSafeCarRacing-v0", max_episode_steps=args.max_steps + 1)),
                                     *c.models.load(), config=c) for v, c in configs.items()}
    print(f"config: {vars(args)}, torch threads {TORCH_THREADS}")
    times: dict[str, dict[bool, list[float]]] = {v: {False: [], True: []} for v in names}
    for env in envs.values():  # warm-up, not recorded: the first calls of torch and the env are slow
        episode(env, WARM_UP_SEED, WARM_UP_STEPS, WARM_UP_TAKEOVER)
    for seed in range(args.episodes):
        for v, env in envs.items():
            for active, ms in episode(env, seed, args.max_steps, args.takeover_at):
                times[v][active].append(ms)
    summarise(times)
    for env in envs.values():
        env.close()


if __name__ == "__main__":
    main()
