"""Risk score the shipped evaluator gives a safe driver, for the paper's 30-step risk horizon and a shorter one.

The expert drives ``--steps`` steps under ``SharedAutonomyWrapper(method="human_only")`` (nothing is
changed, risk is only scored) with the shipped models and trigger settings, and the strided DDIM sampler
of 10 steps; a good trigger keeps its risk below the paper's η = 0.5.
Usage: ``python benchmarks/risk_on_expert.py [--seeds 100000 100001] [--steps 200] [--horizons 0 15]``
"""

from __future__ import annotations

import argparse
import os

os.environ.setdefault("SDL_VIDEODRIVER", "dummy")

import gymnasium as gym  # noqa: E402
import numpy as np  # noqa: E402
import torch  # noqa: E402

import dsafe_env  # noqa: E402,F401
from dsafe_agents.controller import SharedAutonomyConfig  # noqa: E402
from dsafe_agents.drivers import make_driver  # noqa: E402
from dsafe_agents.policies import load_default_models  # noqa: E402
from dsafe_agents.wrapper import SharedAutonomyWrapper  # noqa: E402

PAPER_THRESHOLD = 0.5  # η of the paper (Sec. II-G)
SAMPLER_STEPS = 10  # strided DDIM reverse steps per plan


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--seeds", type=int, nargs="+", default=[100000, 100001])
    parser.add_argument("--steps", type=int, default=200)
    parser.add_argument("--horizons", type=int, nargs="+", default=[0, 15], help="0: the whole 30-step plan")
    parser.add_argument("--driver", default="expert")
    args = parser.parse_args()
    torch.set_num_threads(1)
    print(f"config: {vars(args)}")
    models = load_default_models()
    for h in args.horizons:
        risks, unsafe = [], 0
        cfg = SharedAutonomyConfig().override({"method": "human_only", "sampler.kind": "ddim",
                                               "sampler.steps": SAMPLER_STEPS, "trigger.risk.horizon": h or None})
        for seed in args.seeds:
            env = SharedAutonomyWrapper(gym.make("DSafeCarRacing-v0"), *models, config=cfg)
            driver = make_driver(args.driver)
            obs, info = env.reset(seed=seed)
            driver.reset(env, seed=seed)
            for t in range(args.steps):
                obs, _, term, trunc, info = env.step(driver.act(obs, info))
                unsafe += info["sdf"] <= 0
                if t % cfg.t_exec == 0:
                    risks.append(info["assist"]["risk"])
                if term or trunc:
                    break
            env.close()
        r = np.array(risks)
        print(f"risk horizon {h or 'whole plan'}: {args.driver} risk median {np.median(r):.2f}, mean {r.mean():.2f}, "
              f"above eta={PAPER_THRESHOLD:g} at {100 * (r > PAPER_THRESHOLD).mean():.0f}% of replans "
              f"({len(r)} replans, {unsafe} unsafe steps)")


if __name__ == "__main__":
    main()
