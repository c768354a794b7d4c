"""How safe single guided copilot plans are against ρ, for several guidance settings side by side.

The handover benchmark's Fig. 5a sweep (``dsafe_agents.evaluation.plots.rho_sweep``) for one
guidance setting, run here for several at once on the same trigger situations. The situations are
the first triggers of ``diffusion_safe`` episodes on the development seeds (60000+, disjoint from
the training, calibration and benchmark seeds), with the shipped models and wrapper defaults. At each,
partial diffusion starts from the recorded human plan at each ρ, ``--samples`` plans per setting; a
plan is unsafe when its surrogate rollout leaves the safe set (Eq. 3 ≤ 0). No certificate check or
candidate choice is applied: this is Alg. 1 as the paper runs it, one sample at a time.

Usage: ``python benchmarks/guidance_sweep.py [--episodes 4] [--humans distracted,aggressive,novice]
[--settings sum:0.2,hinge:0.2,sum:0.1,sum:0]`` (``cost:λ0``; λ0 = 0 is the unguided copilot).
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import os
import time
from dataclasses import asdict, dataclass

os.environ.setdefault("SDL_VIDEODRIVER", "dummy")

import numpy as np  # noqa: E402

from dsafe_agents.evaluation.benchmark import BenchmarkConfig, run_benchmark  # noqa: E402
from dsafe_agents.evaluation.plots import rho_sweep  # noqa: E402
from dsafe_agents.wrapper import SharedAutonomyConfig, load_default_models  # noqa: E402


@dataclass
class SweepConfig:
    """What the benchmark measures (every field a flag)."""

    episodes: int = 4  # seeds per human, ``seed ..``
    seed: int = 60_000  # the development seeds
    humans: tuple[str, ...] = ("distracted", "aggressive", "novice")
    settings: tuple[str, ...] = ("sum:0.2", "hinge:0.2", "sum:0.1", "sum:0")
    rhos: tuple[float, ...] = (0.2, 0.4, 0.6, 0.8, 1.0)
    samples: int = 8  # plans per situation, setting and ρ
    max_steps: int = 600
    workers: int = 2

    def __post_init__(self) -> None:
        for name in ("episodes", "samples", "max_steps", "workers"):
            v = getattr(self, name)
            if isinstance(v, bool) or int(v) != v or v < 1:
                raise ValueError(f"--{name.replace('_', '-')} must be an integer >= 1, got {v!r}")
        for s in self.settings:
            parse_setting(s)
        if not all(0.0 < r <= 1.0 for r in self.rhos):
            raise ValueError(f"--rhos must lie in (0, 1], got {self.rhos}")


def parse_setting(text: str) -> tuple[str, float]:
    """``"cost:scale"`` → (cost, λ0), validated."""
    cost, _, scale = text.partition(":")
    try:
        lam = float(scale)
    except ValueError:
        raise ValueError(f"a setting is cost:scale such as sum:0.2, got {text!r}") from None
    if cost not in ("sum", "hinge") or not lam >= 0:
        raise ValueError(f"a setting is cost:scale with cost sum or hinge and scale >= 0, got {text!r}")
    return cost, lam


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    d = SweepConfig()
    p.add_argument("--episodes", type=int, default=d.episodes)
    p.add_argument("--seed", type=int, default=d.seed)
    p.add_argument("--humans", default=",".join(d.humans))
    p.add_argument("--settings", default=",".join(d.settings), help="cost:λ0 pairs, comma-separated")
    p.add_argument("--rhos", default=",".join(str(r) for r in d.rhos))
    p.add_argument("--samples", type=int, default=d.samples)
    p.add_argument("--max-steps", type=int, default=d.max_steps)
    p.add_argument("--workers", type=int, default=d.workers)
    a = p.parse_args()
    try:
        cfg = SweepConfig(a.episodes, a.seed, tuple(h for h in a.humans.split(",") if h),
                          tuple(s for s in a.settings.split(",") if s), tuple(float(r) for r in a.rhos.split(",")),
                          a.samples, a.max_steps, a.workers)
    except ValueError as e:
        p.error(str(e))
    print("config:", json.dumps(asdict(cfg)))
    models = load_default_models()
    assist = SharedAutonomyConfig()
    bench = BenchmarkConfig(episodes=cfg.episodes, humans=cfg.humans, methods=("diffusion_safe",), seed=cfg.seed,
                            max_steps=cfg.max_steps, workers=cfg.workers, assist=assist)
    t = time.perf_counter()
    contexts = [c for c in run_benchmark(bench, models, progress=False)["contexts"] if c["method"] == "diffusion_safe"]
    print(f"{len(contexts)} trigger situations from {cfg.episodes * len(cfg.humans)} drives "
          f"({time.perf_counter() - t:.0f} s)")
    if not contexts:
        raise SystemExit("no episode triggered: nothing to sweep")
    rhos = np.array(cfg.rhos)
    print("\nunsafe single plans (%), by ρ:\n")
    print("| setting | " + " | ".join(f"ρ = {r:g}" for r in rhos) + " |")
    print("|---|" + "---|" * len(rhos))
    for s in cfg.settings:
        cost, lam = parse_setting(s)
        guidance = dataclasses.replace(assist.guidance, cost=cost, scale=lam)
        sweep = rho_sweep(contexts, models, rhos, guidance, samples=cfg.samples, sampler_steps=assist.sampler_steps)
        unsafe = 100 * sweep["unsafe_guided"].mean(0)
        print(f"| {cost}, λ0 = {lam:g} | " + " | ".join(f"{u:.1f}" for u in unsafe) + " |", flush=True)


if __name__ == "__main__":
    main()
