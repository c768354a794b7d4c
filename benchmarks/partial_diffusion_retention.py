"""How much of the human's plan partial diffusion keeps, against ρ, for one or more copilots side by side.

At recorded states of drives by a human preset, the human plan handed to the copilot is the human's
own command held over the horizon, offset by ``-δ .. +δ`` on one action dimension at a time.
Partial diffusion (Alg. 1, unguided: the copilot's prior alone) is run from each offset plan, and the
mean of the first ``--head`` actions of the denoised plans is regressed on the offset. The slope is
the **retention** of that dimension at that ρ: 1 keeps the human's change fully, 0 ignores it (the
output is the copilot's own plan whatever the human commanded, as at ρ = 1). Every copilot sees the
same states, offsets and noise. Each copilot's action range (its normaliser's bounds, which
``clip_sample`` holds its plans to) is printed after the table. The reverse chain is the shipped
``sampler`` section's (``--sampler-kind ddpm`` for the paper's full K-step chain).

Usage: ``python benchmarks/partial_diffusion_retention.py --copilot A.pt [B.pt ...] [--episodes 3]
[--sampler-kind ddim --sampler-steps 10]`` (default: the shipped copilot).
"""

from __future__ import annotations

import argparse
import os
from dataclasses import asdict, dataclass, field
from pathlib import Path

os.environ.setdefault("SDL_VIDEODRIVER", "dummy")

import gymnasium as gym  # noqa: E402
import numpy as np  # noqa: E402
import torch  # noqa: E402

import dsafe_env  # noqa: E402,F401
from dsafe_agents.controller import SharedAutonomyConfig  # noqa: E402
from dsafe_agents.copilot import Copilot  # noqa: E402
from dsafe_agents.defaults import DEFAULTS_DIR  # noqa: E402
from dsafe_agents.diffusion.sampler import SamplerConfig  # noqa: E402
from dsafe_agents.drivers import make_driver  # noqa: E402
from dsafe_agents.partial_diffusion import partial_diffusion  # noqa: E402
from dsafe_agents.wrapper import SharedAutonomyWrapper  # noqa: E402


@dataclass
class RetentionConfig:
    """What the benchmark measures (every field a flag)."""

    episodes: int = 3  # drives, seeds ``seed ..``
    seed: int = 60_000  # the development seeds (disjoint from training and benchmark seeds)
    human: str = "average"  # the preset that drives to the recorded states
    states_per_episode: int = 4  # states taken evenly from steps 20 .. max_steps - 1
    max_steps: int = 200
    rhos: tuple[float, ...] = (0.05, 0.1, 0.2, 0.3, 0.5, 1.0)
    delta: float = 0.3  # the largest offset of the human plan (action units)
    offsets: int = 5  # offsets in [-δ, δ]
    samples: int = 8  # partial-diffusion samples per offset plan
    head: int = 5  # first actions of a plan that are compared (0.5 s at 10 Hz)
    sampler: SamplerConfig = field(default_factory=SamplerConfig)  # the reverse chain (default: the shipped one)

    def __post_init__(self) -> None:
        for name in ("episodes", "states_per_episode", "offsets", "samples", "head"):
            v = getattr(self, name)
            if isinstance(v, bool) or int(v) != v or v < 1:
                raise ValueError(f"--{name.replace('_', '-')} must be an integer >= 1, got {v!r}")
        if self.offsets < 2:
            raise ValueError(f"--offsets must be >= 2 to fit a slope, got {self.offsets}")
        if self.max_steps < 21:
            raise ValueError(f"--max-steps must be >= 21, got {self.max_steps}")
        if not 0 < self.delta <= 1:
            raise ValueError(f"--delta must be in (0, 1], got {self.delta!r}")
        if any(not 0 < r <= 1 for r in self.rhos):
            raise ValueError(f"--rhos must lie in (0, 1], got {self.rhos!r}")


def recorded_windows(cfg: RetentionConfig, copilot: Copilot) -> list[tuple[dict, np.ndarray]]:
    """``(the copilot's observation window, the human's command)`` at the chosen steps of each drive.

    The drives are seeded, so every copilot gets the same states.
    """
    base = gym.make("DSafeCarRacing-v0", max_episode_steps=cfg.max_steps)
    env = SharedAutonomyWrapper(base, copilot=copilot,
                                config=SharedAutonomyConfig().override({"method": "human_only", "trigger.auto": False}))
    picks = set(np.linspace(20, cfg.max_steps - 1, cfg.states_per_episode).astype(int).tolist())
    out = []
    for e in range(cfg.episodes):
        driver = make_driver(f"human:{cfg.human}")
        obs, info = env.reset(seed=cfg.seed + e)
        driver.reset(env, seed=cfg.seed + e)
        for t in range(cfg.max_steps):
            a = driver.act(obs, info)
            obs, _, term, trunc, info = env.step(a)
            if t in picks:
                out.append((env.decision_context()["copilot_window"], np.asarray(a, dtype=np.float32)))
            if term or trunc:
                break
    env.close()
    return out


def retention(cp: Copilot, windows: list, cfg: RetentionConfig) -> np.ndarray:
    """``(len(rhos), 2)`` retention slopes (steer, longitudinal), averaged over the states."""
    offs = np.linspace(-cfg.delta, cfg.delta, cfg.offsets)
    slopes = np.zeros((len(cfg.rhos), 2))
    t_pred = int(cp.config.t_pred)
    sampler = cfg.sampler.build()
    for n, (window, command) in enumerate(windows):
        with torch.no_grad():
            cond = cp.encode_condition(window)
            for i, rho in enumerate(cfg.rhos):
                for dim in range(2):
                    means = []
                    for j, o in enumerate(offs):
                        plan = np.tile(command, (t_pred, 1))
                        plan[:, dim] = np.clip(plan[:, dim] + o, -1.0, 1.0)
                        g = torch.Generator().manual_seed(1000 * n + 10 * j + dim)
                        x = partial_diffusion(cp, cond, rho, human_plan=torch.as_tensor(plan), generator=g,
                                              n=cfg.samples, sampler=sampler)
                        means.append(float(x[:, : cfg.head, dim].mean()))
                    slopes[i, dim] += np.polyfit(offs, means, 1)[0]
    return slopes / len(windows)


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--copilot", type=Path, nargs="+", default=[DEFAULTS_DIR / "copilot.pt"])
    d = RetentionConfig()
    for name in ("episodes", "seed", "states_per_episode", "max_steps", "offsets", "samples", "head"):
        p.add_argument(f"--{name.replace('_', '-')}", type=int, default=getattr(d, name))
    p.add_argument("--human", default=d.human)
    p.add_argument("--delta", type=float, default=d.delta)
    p.add_argument("--rhos", type=float, nargs="+", default=list(d.rhos))
    p.add_argument("--sampler-kind", default=d.sampler.kind, help="ddpm: the full K-step chain; ddim: strided")
    p.add_argument("--sampler-steps", type=int, default=d.sampler.steps, help="network calls per plan of ddim")
    p.add_argument("--threads", type=int, default=1)
    a = p.parse_args()
    if a.threads < 1:
        p.error(f"--threads must be >= 1, got {a.threads}")
    for path in a.copilot:
        if not path.exists():
            p.error(f"--copilot {path}: no such checkpoint")
    torch.set_num_threads(a.threads)
    try:
        cfg = RetentionConfig(a.episodes, a.seed, a.human, a.states_per_episode, a.max_steps, tuple(a.rhos),
                              a.delta, a.offsets, a.samples, a.head, SamplerConfig(a.sampler_kind, a.sampler_steps))
    except ValueError as e:
        p.error(str(e))
    print("config:", asdict(cfg), f"threads={a.threads}")
    print(f"states: {cfg.states_per_episode} from each of {cfg.episodes} drives of human:{cfg.human}\n")
    print("| copilot | " + " | ".join(f"ρ = {r:g}" for r in cfg.rhos) + " |")
    print("|---|" + "---|" * len(cfg.rhos))
    ranges = []
    for path in a.copilot:
        cp = Copilot.load(path)
        bounds = cp.unnormalize_actions(torch.tensor([[-1.0, -1.0], [1.0, 1.0]])).numpy()
        ranges.append(f"{path}: steer {bounds[0, 0]:.2f} … {bounds[1, 0]:.2f}, "
                      f"longitudinal {bounds[0, 1]:.2f} … {bounds[1, 1]:.2f}")
        s = retention(cp, recorded_windows(cfg, cp), cfg)
        print(f"| {path} | " + " | ".join(f"{s[i, 0]:.2f} / {s[i, 1]:.2f}" for i in range(len(cfg.rhos))) + " |")
    print("\nretention = slope of the output's first actions on the human plan's offset (steer / longitudinal);"
          " 1 keeps the human's change, 0 ignores it")
    print("\nthe copilots' action ranges (normaliser bounds; with clip_sample no plan leaves them):")
    for line in ranges:
        print("  " + line)


if __name__ == "__main__":
    main()
