"""Wall time of one shared-autonomy decision: N evaluator samples, the risk score and the guided copilot plan.

Prints median and p95 (ms) of each part with ``torch.set_num_threads(1)`` (``--threads``), for the full K-step DDPM
chain (the paper, ``DDPMSampler``) and for the strided DDIM faster path (``DDIMSampler``): one guided
plan (the paper) and the controller's default certificate-checked plan (``selection.candidates``
candidates; worst case: every ρ level of the escalation tried, the emergency level included when the
guidance has a smoothness term). Before them, one guidance step (Eq. 12: the ``F_hat`` rollout and its
gradient, what guidance computes at every reverse step) for the candidates' batch, and one encoder
call. The settings are the shipped ``SharedAutonomyConfig``'s. Latency does not depend on the weights:
without checkpoints it times freshly initialised models of the default configuration.

Usage: ``python benchmarks/replan_latency.py [--evaluator ckpt] [--copilot ckpt] [--repeats 30] [--fast-steps 10]``
"""

from __future__ import annotations

import argparse
import os
import time
from dataclasses import replace
from pathlib import Path

os.environ.setdefault("SDL_VIDEODRIVER", "dummy")

import gymnasium as gym  # noqa: E402
import numpy as np  # noqa: E402
import torch  # noqa: E402

import dsafe_env  # noqa: E402,F401
from dsafe_agents.controller import SharedAutonomyConfig  # noqa: E402
from dsafe_agents.controller.selection import PlanRequest, certified_plan, escalation_levels  # noqa: E402
from dsafe_agents.copilot import Copilot  # noqa: E402
from dsafe_agents.diffusion.sampler import DDIMSampler, DDPMSampler  # noqa: E402
from dsafe_agents.evaluator import Evaluator  # noqa: E402
from dsafe_agents.guidance import make_guidance  # noqa: E402
from dsafe_agents.models.encoder import VisualAutoencoder  # noqa: E402
from dsafe_agents.risk import MAX_MARGIN, ReplanContext, assess_risk  # noqa: E402
from dsafe_agents.surrogate import BicycleModel  # noqa: E402

WARM_UP_STEPS = 30  # env steps driven before the timed state, so that the car moves
WARM_UP_ACTION = np.array([0.0, 0.5], np.float32)  # straight, half throttle
PARTIAL_RHO = SharedAutonomyConfig().authority.rho_min  # the ramp's first ρ


def timed(fn, repeats: int) -> np.ndarray:
    fn()  # warm-up
    out = []
    for _ in range(repeats):
        t = time.perf_counter()
        fn()
        out.append(time.perf_counter() - t)
    return np.array(out) * 1e3


def window(policy, state: np.ndarray, rng: np.random.Generator) -> dict:
    t = policy.config.t_obs
    w = {"state": np.repeat(state[None], t, 0).astype(np.float32)}
    if policy.config.use_vision:
        w["latent"] = rng.normal(size=(t, policy.config.latent_dim)).astype(np.float32)
    if policy.config.use_action_history:
        w["past_action"] = np.zeros((t, 2), np.float32)
    return w


def parse_args(defaults: SharedAutonomyConfig) -> argparse.Namespace:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--evaluator", type=Path, default=None, help="evaluator checkpoint (default: fresh model)")
    parser.add_argument("--copilot", type=Path, default=None, help="copilot checkpoint (default: fresh model)")
    parser.add_argument("--repeats", type=int, default=30, help="timed calls of each part")
    parser.add_argument("--samples", type=int, default=defaults.trigger.risk.samples,
                        help="N evaluator samples (trigger.risk.samples)")
    parser.add_argument("--fast-steps", type=int, default=defaults.sampler.steps,
                        help="strided reverse steps of the faster path")
    parser.add_argument("--threads", type=int, default=1, help="torch threads")
    args = parser.parse_args()
    for name in ("repeats", "samples", "fast_steps", "threads"):
        if getattr(args, name) < 1:
            parser.error(f"--{name.replace('_', '-')} must be >= 1, got {getattr(args, name)}")
    return args


def main() -> None:
    defaults = SharedAutonomyConfig()  # what the controller runs with
    args = parse_args(defaults)
    torch.set_num_threads(args.threads)
    torch.manual_seed(0)
    ev = Evaluator.load(args.evaluator) if args.evaluator else Evaluator().eval()
    cp = Copilot.load(args.copilot) if args.copilot else Copilot().eval()
    enc = ev.encoder or VisualAutoencoder().eval()
    env = gym.make("DSafeCarRacing-v0")
    obs, _ = env.reset(seed=0)
    for _ in range(WARM_UP_STEPS):
        obs, *_ = env.step(WARM_UP_ACTION)
    cert, dyn = env.unwrapped.certificate, BicycleModel.default()
    state = obs["state"].astype(np.float32)
    rng = np.random.default_rng(0)
    ew, cw = window(ev, state, rng), window(cp, state, rng)
    trig, sel, guide = defaults.trigger.risk, defaults.selection, defaults.guidance
    m = sel.candidates
    gen = torch.Generator().manual_seed(0)
    human = torch.zeros(ev.config.t_pred, 2)
    print(f"config: {vars(args)}, evaluator {ev.config.t_obs}/{ev.config.t_pred} unet {ev.config.unet.channels}, "
          f"copilot {cp.config.t_obs}/{cp.config.t_pred} unet {cp.config.unet.channels}, K={cp.schedule.K}, "
          f"trigger {trig}, selection {sel}, guidance {guide}")

    def report(label: str, ms: np.ndarray) -> float:
        print(f"  {label:40s} median {np.median(ms):7.1f} ms   p95 {np.percentile(ms, 95):7.1f} ms")
        return float(np.median(ms))

    context = ReplanContext(state, cert, dyn)

    def request(sampler, rho: float, plan: torch.Tensor | None, clearance: float, candidates: int) -> PlanRequest:
        return PlanRequest(cp, cw, context, rho, plan, guide, sampler, replace(sel, candidates=candidates),
                           replace(defaults.margin, clearance=clearance), generator=gen)

    def certified(sampler, rho: float, plan: torch.Tensor | None, clearance: float):
        return certified_plan(request(sampler, rho, plan, clearance, m))

    img = obs["image"][None]
    guidance = make_guidance(guide, cert, dyn, state, cp.unnormalize_actions, cp.schedule.K,
                             hinge=defaults.margin.hinge)
    x = torch.rand(m, cp.config.t_pred, 2, generator=gen) * 2 - 1
    k = cp.schedule.K // 2
    print("per reverse step:")
    report(f"guidance (Eq. 12), {m} plans x {cp.config.t_pred} steps", timed(lambda: guidance(x, x, k), args.repeats))
    print("per step:")
    report("encoder, one 96x96 image", timed(lambda: enc.encode(img), args.repeats))
    levels = len(escalation_levels(PARTIAL_RHO, sel.escalate)) + (guide.smoothness > 0)
    paths = (("full DDPM chain (paper)", DDPMSampler()), (f"strided DDIM, {args.fast_steps} steps",
                                                          DDIMSampler(args.fast_steps)))
    for label, sampler in paths:
        print(f"per replan, {label}:")
        plans = ev.sample(ew, None, n=args.samples, generator=gen, sampler=sampler)
        t_ev = report(f"evaluator, N={args.samples} samples", timed(
            lambda s=sampler: ev.sample(ew, None, n=args.samples, generator=gen, sampler=s), args.repeats))
        t_risk = report("risk score (Eq. 3-4)", timed(
            lambda p=plans: assess_risk(p, cert, dyn, state, horizon=trig.horizon, margin=defaults.margin.risk,
                                        inaction=trig.inaction, held_action=WARM_UP_ACTION), args.repeats))
        t_cp = report("guided copilot, rho = 1", timed(
            lambda s=sampler: request(s, 1.0, None, defaults.margin.clearance, 1).draws(), args.repeats))
        report(f"guided copilot, rho = {PARTIAL_RHO:g}", timed(
            lambda s=sampler: request(s, PARTIAL_RHO, human, defaults.margin.clearance, 1).draws(), args.repeats))
        t_cert = report(f"certified, {m} candidates, rho = 1", timed(
            lambda s=sampler: certified(s, 1.0, None, defaults.margin.clearance), args.repeats))
        far = torch.full((ev.config.t_pred, 2), 1.0)  # a plan off the road
        t_worst = report(f"certified, rho {PARTIAL_RHO:g}, all {levels} levels (worst)", timed(
            lambda s=sampler, f=far: certified(s, PARTIAL_RHO, f, MAX_MARGIN), args.repeats))
        total = t_ev + t_risk + t_cp
        print(f"  {'sum (evaluator + risk + rho=1)':40s} median {total:7.1f} ms   (goal < 100 ms)")
        print(f"  {'sum with the certified plan':40s} median {t_ev + t_risk + t_cert:7.1f} ms, worst case "
              f"{t_ev + t_risk + t_worst:7.1f} ms")


if __name__ == "__main__":
    main()
