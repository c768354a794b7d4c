"""Wall time of the networks a replan calls: the evaluator's and the copilot's ε U-Nets and the visual encoder.

Prints median and p90 (ms) of one ε_θ forward pass (the evaluator on a batch of N plans, the copilot on 1
plan, on the candidates' batch and on N plans), of the condition encoding (once per plan) and of one full plan
(``sample``, the whole chain of the model's own sampler), each through every U-Net runtime of ``--runtimes``,
row beside row: ``eager`` torch, ``jit`` (the U-Net's torch.jit trace, ``runtime.backend=jit``) and ``onnx``
(onnxruntime, ``runtime.backend=onnx``), each switched on as the controller does (``DiffusionPolicy.enable_jit``). For
``jit`` and ``onnx`` it also prints the time of the first two calls of each batch size (the trace or export,
then a call that still settles) and the largest difference of their ε from eager mode's. Last, one encoder
call on a single 96×96 image (once per control step) and the U-Net's Mish against
``torch.nn.functional.mish``.

Latency does not depend on the weights: without checkpoints it times freshly initialised models of the
default configuration; ``--shipped`` times the shipped models (``dsafe_agents/defaults``).

Usage: ``python benchmarks/model_latency.py [--threads 1] [--repeats 50] [--plan-repeats 10]
[--runtimes eager,jit,onnx] [--shipped | --evaluator CKPT --copilot CKPT] [--channels 64 128 256]``
"""

from __future__ import annotations

import argparse
import platform
import time
from collections.abc import Callable
from pathlib import Path

import numpy as np
import torch

from dsafe_agents.controller import SharedAutonomyConfig
from dsafe_agents.copilot import Copilot, CopilotConfig
from dsafe_agents.diffusion import UNetConfig
from dsafe_agents.diffusion.unet import Mish
from dsafe_agents.evaluator import Evaluator, EvaluatorConfig
from dsafe_agents.loading import load_default_models
from dsafe_agents.models.encoder import VisualAutoencoder

RUNTIMES = ("eager", "jit", "onnx")
WARM_UP_CALLS = 3  # untimed calls before each timing
DIFFUSION_STEP = 25  # the k of the timed ε calls: a network's cost does not depend on it
IMAGE_SIZE = 96  # pixels of the encoder's square input
MISH_SHAPE = (15, 64, 30)  # a U-Net activation: N plans × the first level's channels × t_pred


def timed(fn: Callable[[], object], repeats: int) -> np.ndarray:
    """Wall time (ms) of ``repeats`` calls of ``fn``, after ``WARM_UP_CALLS`` untimed ones."""
    for _ in range(WARM_UP_CALLS):
        fn()
    out = []
    for _ in range(repeats):
        t = time.perf_counter()
        fn()
        out.append(time.perf_counter() - t)
    return np.array(out) * 1e3


def window(policy: Evaluator | Copilot, rng: np.random.Generator) -> dict[str, np.ndarray]:
    """A random observation window of ``policy``'s inputs."""
    c = policy.config
    w = {"state": rng.normal(size=(c.t_obs, 5)).astype(np.float32)}
    if c.use_vision:
        w["latent"] = rng.normal(size=(c.t_obs, c.latent_dim)).astype(np.float32)
    if c.use_action_history:
        w["past_action"] = rng.uniform(-1, 1, size=(c.t_obs, 2)).astype(np.float32)
    return w


def set_runtime(policy: Evaluator | Copilot, runtime: str) -> None:
    """Run ``policy``'s inference-time U-Net calls through ``runtime`` (one of ``RUNTIMES``), caches emptied."""
    policy.enable_jit(False)
    if runtime != "eager":
        policy.enable_jit(onnx=runtime == "onnx")


def load_models(args: argparse.Namespace) -> tuple[Evaluator, Copilot]:
    """The evaluator and copilot the options name, in eval mode."""
    if args.shipped:
        ev, co, _ = load_default_models()
        return ev.eval(), co.eval()
    kw = {"unet": UNetConfig(channels=tuple(args.channels))} if args.channels else {}
    ev = Evaluator.load(args.evaluator) if args.evaluator else Evaluator(EvaluatorConfig(**kw))
    co = Copilot.load(args.copilot) if args.copilot else Copilot(CopilotConfig(**kw))
    return ev.eval(), co.eval()


def case_rows(name: str, m: Evaluator | Copilot, batch: int, runtimes: list[str], args: argparse.Namespace,
              rng: np.random.Generator, *, plan: bool) -> list[tuple[str, np.ndarray]]:
    """The rows of one model and batch size: ε forward per runtime, then (``plan``) the condition encoding and
    the full plan per runtime. Prints the first calls and the difference from eager mode of each compiled path."""
    w = window(m, rng)
    cond = m.encode_condition(w)
    x = torch.randn(batch, m.config.t_pred, 2)
    gen = torch.Generator().manual_seed(0)
    rows = []
    set_runtime(m, "eager")
    eager_eps = m.predict_noise(cond, x, DIFFUSION_STEP)
    for runtime in runtimes:
        set_runtime(m, runtime)
        if runtime != "eager":
            first = []
            for _ in range(2):
                t = time.perf_counter()
                eps = m.predict_noise(cond, x, DIFFUSION_STEP)
                first.append((time.perf_counter() - t) * 1e3)
            print(f"{name} batch {batch}, {runtime}: first call {first[0]:.1f} ms, second {first[1]:.1f} ms, "
                  f"largest |eps - eager eps| {float((eps - eager_eps).abs().max()):.1e}")
        rows.append((f"{name} eps forward, batch {batch}, {runtime}",
                     timed(lambda: m.predict_noise(cond, x, DIFFUSION_STEP), args.repeats)))
    if plan:
        rows.append((f"{name} encode_condition", timed(lambda: m.encode_condition(w), args.repeats)))
        for runtime in runtimes:
            set_runtime(m, runtime)
            rows.append((f"{name} sample n={batch} (whole chain), {runtime}",
                         timed(lambda: m.sample(w, n=batch, generator=gen), args.plan_repeats)))
    set_runtime(m, "eager")
    return rows


def parse_args() -> argparse.Namespace:
    defaults = SharedAutonomyConfig()  # the controller's shipped settings
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--threads", type=int, default=1, help="torch (and onnxruntime) threads")
    ap.add_argument("--repeats", type=int, default=50, help="repeats of each forward-pass timing")
    ap.add_argument("--plan-repeats", type=int, default=10, help="repeats of each full-plan timing")
    ap.add_argument("--samples", type=int, default=defaults.trigger.risk.samples,
                    help="N evaluator samples per decision (trigger.risk.samples)")
    ap.add_argument("--candidates", type=int, default=defaults.selection.candidates,
                    help="copilot candidates per replan (selection.candidates)")
    ap.add_argument("--runtimes", default=",".join(RUNTIMES), help=f"comma-separated, of {', '.join(RUNTIMES)}")
    ap.add_argument("--shipped", action="store_true", help="time the shipped models (dsafe_agents/defaults)")
    ap.add_argument("--evaluator", type=Path, default=None, help="evaluator checkpoint (default: a fresh model)")
    ap.add_argument("--copilot", type=Path, default=None, help="copilot checkpoint (default: a fresh model)")
    ap.add_argument("--channels", type=int, nargs="+", default=None, help="U-Net channels of fresh models")
    args = ap.parse_args()
    for name in ("threads", "repeats", "plan_repeats", "samples", "candidates"):
        if getattr(args, name) < 1:
            ap.error(f"--{name.replace('_', '-')} must be >= 1, got {getattr(args, name)}")
    args.runtimes = [r for r in args.runtimes.split(",") if r]
    if not args.runtimes or any(r not in RUNTIMES for r in args.runtimes):
        ap.error(f"--runtimes must name some of {', '.join(RUNTIMES)}, got {','.join(args.runtimes)!r}")
    if (args.shipped or args.channels) and (args.evaluator or args.copilot):
        ap.error("--shipped and --channels choose the models: leave out --evaluator / --copilot")
    if args.shipped and args.channels:
        ap.error("--channels builds fresh models: leave out --shipped")
    return args


def main() -> None:
    args = parse_args()
    torch.set_num_threads(args.threads)
    torch.manual_seed(0)
    rng = np.random.default_rng(0)
    ev, co = load_models(args)
    enc = co.encoder or VisualAutoencoder().eval()
    n = args.samples
    print(f"torch {torch.__version__}, {args.threads} thread(s), {platform.processor() or platform.machine()}")
    for name, m in (("evaluator", ev), ("copilot", co)):
        c = m.config
        params = sum(p.numel() for p in m.obs_encoder.parameters()) + sum(p.numel() for p in m.unet.parameters())
        print(f"{name}: t_obs={c.t_obs} t_pred={c.t_pred} K={c.num_diffusion_steps} unet={c.unet} params={params}")
    rows = []
    with torch.no_grad():
        cases = (("evaluator", ev, n, True), ("copilot", co, 1, True), ("copilot", co, args.candidates, True),
                 ("copilot", co, n, False))
        for name, m, batch, plan in cases:
            rows += case_rows(name, m, batch, args.runtimes, args, rng, plan=plan)
        h = torch.randn(*MISH_SHAPE)
        shape = "x".join(map(str, MISH_SHAPE))
        rows.append((f"torch.nn.functional.mish on {shape}", timed(lambda: torch.nn.functional.mish(h),
                                                                   args.repeats)))
        rows.append((f"unet.Mish (one exp) on {shape}", timed(lambda: Mish()(h), args.repeats)))
        img = rng.integers(0, 255, size=(IMAGE_SIZE, IMAGE_SIZE, 3), dtype=np.uint8)
        rows.append((f"encoder.encode, 1 image of {IMAGE_SIZE}x{IMAGE_SIZE}", timed(lambda: enc.encode(img),
                                                                                   args.repeats)))
    seen = set()
    for label, t in rows:  # the copilot's two cases of one batch size time the same calls: printed once
        if label not in seen:
            seen.add(label)
            print(f"{label:48s} median {np.median(t):8.3f} ms   p90 {np.percentile(t, 90):8.3f} ms")


if __name__ == "__main__":
    main()
