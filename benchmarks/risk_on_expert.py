"""Risk score the shipped evaluator gives a safe driver, for the paper's 30-step risk horizon and a shorter one.

The expert drives ``--steps`` steps under ``SharedAutonomyWrapper(method="human_only")`` (nothing is
changed, risk is only scored); a good trigger keeps its risk below η = 0.5.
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
from dsafe_agents import SharedAutonomyConfig, SharedAutonomyWrapper  # noqa: E402
from dsafe_agents.drivers import make_driver  # noqa: E402


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--seeds", type=int, nargs="+", default=[100000, 100001])
    parser.add_argument("--steps", type=int, default=200)
    parser.add_argument("--horizons", type=int, nargs="+", default=[0, 15], help="0: the whole 30-step plan")
    parser.add_argument("--driver", default="expert")
    args = parser.parse_args()
    torch.set_num_threads(1)
    print(f"config: {vars(args)}")
    for h in args.horizons:
        risks, unsafe = [], 0
        for seed in args.seeds:
            cfg = SharedAutonomyConfig(method="human_only", sampler_steps=10, risk_horizon=h or None)
            env = SharedAutonomyWrapper(gym.make("DSafeCarRacing-v0"), config=cfg)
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
        r = np.array(risks)
        print(f"risk horizon {h or 'whole plan'}: {args.driver} risk median {np.median(r):.2f}, mean {r.mean():.2f}, "
              f"above eta=0.5 at {100 * (r > 0.5).mean():.0f}% of replans ({len(r)} replans, {unsafe} unsafe steps)")


if __name__ == "__main__":
    main()
