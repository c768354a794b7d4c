"""Per-forward and per-plan wall time of the evaluator and copilot U-Nets and of the visual encoder.

Prints median and p90 (ms) of: one ε_θ forward pass (the evaluator on a batch of N
plans of t_pred = 30, the copilot on 1 and on N plans of t_pred = 15), the condition
encoding (once per plan), one full K-step plan (``sample``), and one encoder call on
a single 96×96 image (once per control step). ``--trace`` adds the same forwards and plans through the
U-Net's jit trace (``DiffusionPolicy.enable_jit``), each beside its eager row, and the time of the first
two calls of each traced shape. Latency does not depend on the
weights: without checkpoints it times freshly initialised default models.

Usage: ``python benchmarks/model_latency.py [--threads 2] [--repeats 50] [--evaluator ckpt] [--copilot ckpt]
[--trace]``
"""

from __future__ import annotations

import argparse
import platform
import time
from pathlib import Path

import numpy as np
import torch

from dsafe_agents.controller import SharedAutonomyConfig
from dsafe_agents.copilot import Copilot, CopilotConfig
from dsafe_agents.diffusion import UNetConfig
from dsafe_agents.evaluator import Evaluator, EvaluatorConfig
from dsafe_agents.models.encoder import VisualAutoencoder


def timed(fn, repeats: int) -> np.ndarray:
    for _ in range(3):
        fn()
    out = []
    for _ in range(repeats):
        t = time.perf_counter()
        fn()
        out.append(time.perf_counter() - t)
    return np.array(out) * 1e3


def window(policy, rng: np.random.Generator) -> dict:
    c = policy.config
    w = {"state": rng.normal(size=(c.t_obs, 5)).astype(np.float32)}
    if c.use_vision:
        w["latent"] = rng.normal(size=(c.t_obs, c.latent_dim)).astype(np.float32)
    if c.use_action_history:
        w["past_action"] = rng.uniform(-1, 1, size=(c.t_obs, 2)).astype(np.float32)
    return w


def main() -> None:
    defaults = SharedAutonomyConfig()  # the controller's shipped settings
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--repeats", type=int, default=50, help="repeats of each forward-pass timing")
    ap.add_argument("--plan-repeats", type=int, default=10, help="repeats of each full-plan timing")
    ap.add_argument("--samples", type=int, default=defaults.trigger.risk.samples,
                    help="N evaluator samples per decision (trigger.risk.samples)")
    ap.add_argument("--candidates", type=int, default=defaults.selection.candidates,
                    help="copilot candidates per replan (selection.candidates)")
    ap.add_argument("--evaluator", type=Path, default=None)
    ap.add_argument("--copilot", type=Path, default=None)
    ap.add_argument("--channels", type=int, nargs="+", default=None, help="U-Net channels of fresh models")
    ap.add_argument("--trace", action="store_true",
                    help="also time the U-Net through its torch.jit trace (DiffusionPolicy.enable_jit)")
    args = ap.parse_args()
    for name in ("threads", "repeats", "plan_repeats", "samples", "candidates"):
        if getattr(args, name) < 1:
            ap.error(f"--{name.replace('_', '-')} must be >= 1, got {getattr(args, name)}")
    torch.set_num_threads(args.threads)
    torch.manual_seed(0)
    rng = np.random.default_rng(0)
    if args.channels and (args.evaluator or args.copilot):
        raise SystemExit("--channels builds fresh models: leave out --evaluator / --copilot")
    kw = {"unet": UNetConfig(channels=tuple(args.channels))} if args.channels else {}
    ev = (Evaluator.load(args.evaluator) if args.evaluator else Evaluator(EvaluatorConfig(**kw))).eval()
    co = (Copilot.load(args.copilot) if args.copilot else Copilot(CopilotConfig(**kw))).eval()
    enc = co.encoder or VisualAutoencoder().eval()
    n = args.samples
    print(f"torch {torch.__version__}, {args.threads} thread(s), {platform.processor() or platform.machine()}")
    for name, m in (("evaluator", ev), ("copilot", co)):
        c = m.config
        params = sum(p.numel() for p in m.obs_encoder.parameters()) + sum(p.numel() for p in m.unet.parameters())
        print(f"{name}: t_obs={c.t_obs} t_pred={c.t_pred} K={c.num_diffusion_steps} unet={c.unet} params={params}")
    rows = []
    g = torch.Generator().manual_seed(0)
    with torch.no_grad():
        cases = (("evaluator", ev, n), ("copilot", co, 1), ("copilot", co, args.candidates), ("copilot", co, n))
        for name, m, b in cases:
            w = window(m, rng)
            cond = m.encode_condition(w)
            x = torch.randn(b, m.config.t_pred, 2)
            rows.append((f"{name} eps forward, batch {b}", timed(lambda m=m, c=cond, x=x: m.predict_noise(c, x, 25),
                                                                  args.repeats)))
            if args.trace:  # the library's path: DiffusionPolicy.enable_jit, as the wrapper runs it
                m.enable_jit(False)
                m.enable_jit()
                first = []
                for _ in range(2):  # the first call of a shape traces it, the second still settles
                    t = time.perf_counter()
                    m.predict_noise(cond, x, 25)
                    first.append((time.perf_counter() - t) * 1e3)
                print(f"{name} batch {b}, jit: first call {first[0]:.1f} ms, second {first[1]:.1f} ms")
                rows.append((f"{name} eps forward, batch {b}, jit",
                             timed(lambda m=m, c=cond, x=x: m.predict_noise(c, x, 25), args.repeats)))
                m.enable_jit(False)
            if b != 1 or name == "copilot":
                rows.append((f"{name} encode_condition", timed(lambda m=m, w=w: m.encode_condition(w), args.repeats)))
                rows.append((f"{name} sample n={b} (K steps)",
                             timed(lambda m=m, w=w, b=b: m.sample(w, n=b, generator=g), args.plan_repeats)))
                if args.trace:
                    m.enable_jit()
                    rows.append((f"{name} sample n={b} (K steps), jit",
                                 timed(lambda m=m, w=w, b=b: m.sample(w, n=b, generator=g), args.plan_repeats)))
                    m.enable_jit(False)
        from dsafe_agents.diffusion.unet import Mish

        h = torch.randn(n, 64, 30)
        rows.append(("torch.nn.Mish on 15x64x30", timed(lambda: torch.nn.functional.mish(h), args.repeats)))
        rows.append(("unet.Mish (one exp) on 15x64x30", timed(lambda: Mish()(h), args.repeats)))
        img = rng.integers(0, 255, size=(96, 96, 3), dtype=np.uint8)
        rows.append(("encoder.encode, 1 image", timed(lambda: enc.encode(img), args.repeats)))
    seen = set()
    for label, t in rows:
        if label in seen:
            continue
        seen.add(label)
        print(f"{label:40s} median {np.median(t):8.3f} ms   p90 {np.percentile(t, 90):8.3f} ms")


if __name__ == "__main__":
    main()
