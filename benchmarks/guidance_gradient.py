"""Wall time of one safety-guidance gradient (Eq. 5, Alg. 1 lines 8-10): the written-out adjoint against autograd.

One ``SafetyTerm.gradient`` call for the copilot's batch of candidate plans (``selection.candidates`` plans of
``t_pred`` steps), as the copilot's reverse process calls it at every reverse step, on a DSafeCarRacing-v0 track
with the car under way, the shipped surrogate ``F_hat``, the shipped copilot's action normaliser and the shipped
guidance settings. Side by side, interleaved call by call on the same plans:

* ``adjoint``: the library's gradient (the rollout and its explicit reverse pass, compiled loops on numpy), with the
  conversion of the estimate to numpy and back that a reverse step pays;
* ``autograd``: the reference, ``torch.autograd.grad`` of ``safety_cost`` through the same rollout and certificate;
* ``forward``: ``safety_cost`` alone under ``torch.no_grad`` (the rollout and the certificate, no gradient), the
  part of either that no backward pass can save.

Printed: median and p95 (µs) of each, the largest difference between the two gradients, and the ratios of
autograd over adjoint. Torch runs on one thread.

Usage: ``python benchmarks/guidance_gradient.py [--repeats 2000] [--candidates 8] [--seed 0]``
"""

from __future__ import annotations

import argparse
import os
import time

os.environ.setdefault("SDL_VIDEODRIVER", "dummy")

import gymnasium as gym  # noqa: E402
import numpy as np  # noqa: E402
import torch  # noqa: E402

import dsafe_env  # noqa: E402,F401
from dsafe_agents.controller import SharedAutonomyConfig  # noqa: E402
from dsafe_agents.copilot import Copilot  # noqa: E402
from dsafe_agents.defaults import DEFAULTS_DIR, verify_shipped  # noqa: E402
from dsafe_agents.guidance import Guidance, SafetyTerm, safety_cost  # noqa: E402
from dsafe_agents.surrogate import BicycleModel  # noqa: E402

TORCH_THREADS = 1  # the fastest setting on the project's 2-core machines
WARM_UP_STEPS = 30  # env steps driven before the timed state, so that the car moves
WARM_UP_ACTION = np.array([0.0, 0.5], np.float32)  # straight, half throttle
WARM_UP_CALLS = 20  # untimed calls of each variant: the first calls of torch are slow
PREV_ACTION = (0.1, 0.5)  # the action executed before the plans (the rollout's initial wheel angle)


def autograd_gradient(term: SafetyTerm, x0_hat: torch.Tensor) -> torch.Tensor:
    """The reference: autograd of Eq. 5's ``J_safe`` summed over the plans, with respect to the normalised plans."""
    with torch.enable_grad():
        x = x0_hat.detach().clone().requires_grad_(True)
        j = safety_cost(term.certificate, term.dynamics, term.state, term.unnormalize(x), term.prev_action, term.hinge)
        (g,) = torch.autograd.grad(j.sum(), x)
    return g


def forward_cost(term: SafetyTerm, x0_hat: torch.Tensor) -> torch.Tensor:
    """``J_safe`` of each plan without its gradient."""
    with torch.no_grad():
        return safety_cost(term.certificate, term.dynamics, term.state, term.unnormalize(x0_hat), term.prev_action,
                           term.hinge)


def main() -> None:
    defaults = SharedAutonomyConfig()
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--repeats", type=int, default=2000, help="timed calls of each variant")
    parser.add_argument("--candidates", type=int, default=defaults.selection.candidates,
                        help="plans per call (selection.candidates)")
    parser.add_argument("--seed", type=int, default=0, help="track seed and plan seed")
    args = parser.parse_args()
    for name in ("repeats", "candidates"):
        if getattr(args, name) < 1:
            parser.error(f"--{name} must be >= 1, got {getattr(args, name)}")
    torch.set_num_threads(TORCH_THREADS)
    env = gym.make("DSafeCarRacing-v0")
    obs, _ = env.reset(seed=args.seed)
    for _ in range(WARM_UP_STEPS):
        obs, *_ = env.step(WARM_UP_ACTION)
    cert = env.unwrapped.certificate
    env.close()
    copilot, dyn, guide = Copilot.load(verify_shipped(DEFAULTS_DIR / "copilot.pt")), BicycleModel.default(), \
        defaults.guidance
    term = SafetyTerm(cert, dyn, torch.as_tensor(obs["state"], dtype=torch.float32), copilot.unnormalize_actions,
                      copilot.schedule.K, scale=guide.scale, normalize=guide.normalize,
                      prev_action=torch.tensor(PREV_ACTION), hinge=guide.hinge)
    gen = torch.Generator().manual_seed(args.seed)
    x = torch.rand(args.candidates, copilot.config.t_pred, 2, generator=gen) * 2 - 1
    as_plan = Guidance([term], copilot.unnormalize_actions).estimate  # the numpy estimate the terms take
    variants = {"adjoint": lambda p: torch.from_numpy(term.gradient(as_plan(p))),
                "autograd": lambda p: autograd_gradient(term, p), "forward": lambda p: forward_cost(term, p)}
    print(f"config: {vars(args)}, {args.candidates} plans x {copilot.config.t_pred} steps, guidance {guide}, "
          f"torch threads {TORCH_THREADS}, torch {torch.__version__}")
    diff = float((variants["adjoint"](x) - variants["autograd"](x)).abs().max())
    size = float(variants["autograd"](x).abs().max())
    for _ in range(WARM_UP_CALLS):
        for fn in variants.values():
            fn(x)
    times: dict[str, list[float]] = {v: [] for v in variants}
    for _ in range(args.repeats):
        for v, fn in variants.items():
            start = time.perf_counter()
            fn(x)
            times[v].append((time.perf_counter() - start) * 1e6)
    stats = {v: (float(np.median(t)), float(np.percentile(t, 95))) for v, t in times.items()}
    for v, (med, p95) in stats.items():
        print(f"  {v:10s} median {med:8.1f} us   p95 {p95:8.1f} us")
    (am, ap), (gm, gp) = stats["adjoint"], stats["autograd"]
    print(f"autograd / adjoint: median {gm / am:.2f}x, p95 {gp / ap:.2f}x; "
          f"forward / adjoint: median {stats['forward'][0] / am:.2f}x")
    print(f"largest |adjoint - autograd| {diff:.3g} (largest |gradient| {size:.3g})")


if __name__ == "__main__":
    main()
