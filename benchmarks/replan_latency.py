"""Wall time of one shared-autonomy decision: N evaluator samples, the risk score and the guided copilot plan.

Prints median and p95 (ms) of each part with ``torch.set_num_threads(2)``, for
the full K-step DDPM chain (the paper) and for the strided DDIM faster path:
one guided plan (the paper) and the wrapper's default certificate-checked
plan (``plan_candidates`` candidates; worst case: every ρ level of the
escalation tried). Side by side, the ``F_hat`` rollout with its gradient (what
guidance computes at every reverse step): the per-step loop of
``bicycle_step`` with the parameters tracked by autograd (the project's first
implementation) against the unrolled ``bicycle_rollout`` of a frozen model.
Latency does not depend on the weights: without checkpoints it times
freshly initialised models of the default configuration.

Usage: ``python benchmarks/replan_latency.py [--evaluator ckpt] [--copilot ckpt] [--repeats 30] [--fast-steps 10]``
"""

from __future__ import annotations

import argparse
import os
import time
from pathlib import Path

os.environ.setdefault("SDL_VIDEODRIVER", "dummy")

import gymnasium as gym  # noqa: E402
import numpy as np  # noqa: E402
import torch  # noqa: E402
from dsafe_agents.diffusion.strided import sample_policy  # noqa: E402
from dsafe_agents.handover import certified_plan, guided_plan  # noqa: E402

import dsafe_env  # noqa: E402,F401
from dsafe_agents.copilot import Copilot  # noqa: E402
from dsafe_agents.evaluator import Evaluator  # noqa: E402
from dsafe_agents.models.encoder import VisualAutoencoder  # noqa: E402
from dsafe_agents.risk import RiskConfig, assess_risk  # noqa: E402
from dsafe_agents.surrogate import BicycleModel  # noqa: E402
from dsafe_agents.wrapper import SharedAutonomyConfig  # noqa: E402
from dsafe_env.kinematics import bicycle_rollout, bicycle_step, model_state  # noqa: E402


def timed(fn, repeats: int) -> np.ndarray:
    fn()  # warm-up
    out = []
    for _ in range(repeats):
        t = time.perf_counter()
        fn()
        out.append(time.perf_counter() - t)
    return np.array(out) * 1e3


def looped_rollout(q0: torch.Tensor, actions: torch.Tensor, p) -> torch.Tensor:
    """The peer of ``bicycle_rollout``: ``bicycle_step`` applied once per step."""
    q, out = q0, []
    for k in range(actions.shape[-2]):
        q = bicycle_step(q, actions[..., k, :], p)
        out.append(q)
    return torch.stack(out, dim=-2)


def rollout_gradient(rollout, q0: torch.Tensor, plans: torch.Tensor, p) -> torch.Tensor:
    x = plans.clone().requires_grad_(True)
    (g,) = torch.autograd.grad(rollout(q0, x, p)[..., :2].sum(), x)
    return g


def window(policy, state: np.ndarray, rng: np.random.Generator) -> dict:
    t = policy.config.t_obs
    w = {"state": np.repeat(state[None], t, 0).astype(np.float32)}
    if policy.config.use_vision:
        w["latent"] = rng.normal(size=(t, policy.config.latent_dim)).astype(np.float32)
    if policy.config.use_action_history:
        w["past_action"] = np.zeros((t, 2), np.float32)
    return w


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--evaluator", type=Path, default=None, help="evaluator checkpoint (default: fresh model)")
    parser.add_argument("--copilot", type=Path, default=None, help="copilot checkpoint (default: fresh model)")
    parser.add_argument("--repeats", type=int, default=30)
    parser.add_argument("--samples", type=int, default=RiskConfig().num_samples, help="N evaluator samples")
    parser.add_argument("--fast-steps", type=int, default=10, help="strided reverse steps of the faster path")
    parser.add_argument("--threads", type=int, default=2)
    args = parser.parse_args()
    torch.set_num_threads(args.threads)
    torch.manual_seed(0)
    ev = Evaluator.load(args.evaluator) if args.evaluator else Evaluator().eval()
    cp = Copilot.load(args.copilot) if args.copilot else Copilot().eval()
    enc = ev.encoder or VisualAutoencoder().eval()
    env = gym.make("DSafeCarRacing-v0")
    obs, _ = env.reset(seed=0)
    for _ in range(30):
        obs, *_ = env.step(np.array([0.0, 0.5], np.float32))
    cert, dyn = env.unwrapped.certificate, BicycleModel.default()
    state = obs["state"].astype(np.float32)
    rng = np.random.default_rng(0)
    ew, cw = window(ev, state, rng), window(cp, state, rng)
    defaults = SharedAutonomyConfig()  # what the wrapper runs with
    risk_cfg = RiskConfig(args.samples, defaults.risk_threshold, defaults.risk_horizon, defaults.risk_margin,
                          defaults.risk_inaction)
    m = defaults.plan_candidates
    guide = defaults.guidance
    gen = torch.Generator().manual_seed(0)
    human = torch.zeros(ev.config.t_pred, 2)
    print(f"config: {vars(args)}, evaluator {ev.config.t_obs}/{ev.config.t_pred} unet {ev.config.unet.channels}, "
          f"copilot {cp.config.t_obs}/{cp.config.t_pred} unet {cp.config.unet.channels}, K={cp.schedule.K}, "
          f"risk {risk_cfg}, guidance {guide}")

    def report(label: str, ms: np.ndarray) -> float:
        print(f"  {label:34s} median {np.median(ms):7.1f} ms   p95 {np.percentile(ms, 95):7.1f} ms")
        return float(np.median(ms))

    img = obs["image"][None]
    print(f"F_hat rollout + gradient, {m} plans x {cp.config.t_pred} steps (one guidance step):")
    q0 = model_state(torch.as_tensor(state)).expand(m, 5)
    plans = torch.rand(m, cp.config.t_pred, 2, generator=gen) * 2 - 1
    tracked = BicycleModel.default().requires_grad_(True)._params(torch.float32)
    frozen = dyn._params(torch.float32)
    t_loop = report("per-step loop, tracked parameters", timed(
        lambda: rollout_gradient(looped_rollout, q0, plans, tracked), args.repeats))
    t_unrolled = report("unrolled, frozen model (default)", timed(
        lambda: rollout_gradient(bicycle_rollout, q0, plans, frozen), args.repeats))
    print(f"  speed-up {t_loop / t_unrolled:.1f}x")
    print("per step (wrapper):")
    report("encoder, one 96x96 image", timed(lambda: enc.encode(img), args.repeats))
    paths = (("full DDPM chain (paper)", None), (f"strided DDIM, {args.fast_steps} steps", args.fast_steps))
    for label, steps in paths:
        print(f"per replan, {label}:")
        plans = sample_policy(ev, ew, None, args.samples, gen, steps)
        t_ev = report(f"evaluator, N={args.samples} samples", timed(
            lambda s=steps: sample_policy(ev, ew, None, args.samples, gen, s), args.repeats))
        t_risk = report("risk score (Eq. 3-4)", timed(
            lambda p=plans: assess_risk(p, cert, dyn, state, risk_cfg, None, [0.0, 0.5]), args.repeats))
        t_cp = report("guided copilot, rho = 1", timed(
            lambda s=steps: guided_plan(cp, cw, state, cert, dyn, 1.0, None, guide, None, gen, 1, s), args.repeats))
        report("guided copilot, rho = 0.3", timed(
            lambda s=steps: guided_plan(cp, cw, state, cert, dyn, 0.3, human, guide, None, gen, 1, s), args.repeats))
        t_cert = report(f"certified, {m} candidates, rho = 1", timed(
            lambda s=steps: certified_plan(cp, cw, state, cert, dyn, 1.0, None, guide, None, gen, m, s), args.repeats))
        far = torch.full((ev.config.t_pred, 2), 1.0)  # a plan off the road: every escalation level is tried
        t_worst = report("certified, rho 0.3 -> 0.65 -> 1 (worst)", timed(
            lambda s=steps, f=far: certified_plan(cp, cw, state, cert, dyn, 0.3, f, guide, None, gen, m, s, margin=1e9),
            args.repeats))
        total = t_ev + t_risk + t_cp
        print(f"  {'sum (evaluator + risk + rho=1)':34s} median {total:7.1f} ms   (goal < 100 ms)")
        print(f"  {'sum with the certified plan':34s} median {t_ev + t_risk + t_cert:7.1f} ms, worst case "
              f"{t_ev + t_risk + t_worst:7.1f} ms")


if __name__ == "__main__":
    main()
