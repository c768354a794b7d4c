"""Train a Stable-Baselines3 PPO agent while the Diffusion-SAFE copilot assists it.

    .venv/bin/python examples/train_sb3_under_assist.py --timesteps 4096 --out outputs/ppo_assisted.zip

The SharedAutonomyWrapper is an ordinary Gymnasium env whose actions are the
"human's": PPO proposes actions, the wrapper executes them or, when its risk
trigger fires, the copilot's plan, and PPO learns from what happened. The
agent sees only the state observation (``StateObservation``) to keep the
example light; the wrapper itself still builds its windows from the full
observation underneath. At the end the script prints how often the copilot
had to take over and how often the car left the safe set.
"""

from __future__ import annotations

import argparse
import os
import sys
import time

sys.path.insert(0, os.path.join(os.path.dirname(__file__), ".."))


def main(argv: list[str] | None = None) -> int:
    import gymnasium as gym
    import torch
    from stable_baselines3 import PPO
    from stable_baselines3.common.callbacks import BaseCallback

    import dsafe_env  # noqa: F401
    from dsafe_agents import SharedAutonomyConfig, SharedAutonomyWrapper
    from dsafe_agents.configuration import parse_assignments
    from dsafe_agents.copilot import Copilot
    from dsafe_agents.drivers.sb3 import StateObservation
    from dsafe_agents.evaluator import Evaluator

    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--timesteps", type=int, default=4096, help="PPO environment steps")
    p.add_argument("--max-steps", type=int, default=300, help="step limit of an episode")
    p.add_argument("--seed", type=int, default=0, help="seed of PPO and of the tracks")
    p.add_argument("--evaluator", default=None, help="evaluator checkpoint (default: shipped)")
    p.add_argument("--copilot", default=None, help="copilot checkpoint (default: shipped)")
    p.add_argument("--sampler-steps", type=int, default=10, help="strided reverse steps per plan (speed)")
    p.add_argument("--set", action="append", default=[], metavar="NAME=VALUE", dest="overrides",
                   help="override a SharedAutonomyConfig field by its dotted name (repeatable)")
    p.add_argument("--out", default="outputs/ppo_assisted.zip", help="where the trained model is saved")
    args = p.parse_args(argv)
    if args.timesteps < 64:
        raise SystemExit(f"--timesteps must be >= 64, got {args.timesteps}")
    try:
        config = SharedAutonomyConfig().override({"sampler.kind": "ddim", "sampler.steps": args.sampler_steps,
                                                  **parse_assignments(args.overrides)})
    except ValueError as e:
        p.error(str(e))
    torch.set_num_threads(1)
    ev = Evaluator.load(args.evaluator) if args.evaluator else None
    cp = Copilot.load(args.copilot) if args.copilot else None
    assisted = SharedAutonomyWrapper(
        gym.make("DSafeCarRacing-v0", max_episode_steps=args.max_steps), ev, cp,
        config=config,
    )
    env = StateObservation(assisted)
    env.reset(seed=args.seed)
    env.action_space.seed(args.seed)

    class AssistStats(BaseCallback):
        def __init__(self) -> None:
            super().__init__()
            self.active = self.unsafe = self.steps = 0

        def _on_step(self) -> bool:
            info = self.locals["infos"][0]
            self.steps += 1
            self.active += bool(info["assist"]["active"])
            self.unsafe += bool(info["sdf"] <= 0)
            return True

    stats = AssistStats()
    model = PPO("MlpPolicy", env, n_steps=min(1024, args.timesteps), batch_size=64, seed=args.seed, device="cpu",
                verbose=0)
    t0 = time.perf_counter()
    model.learn(total_timesteps=args.timesteps, callback=stats, progress_bar=False)
    os.makedirs(os.path.dirname(os.path.abspath(args.out)), exist_ok=True)
    model.save(args.out)
    print(f"trained PPO under assistance for {stats.steps} steps in {time.perf_counter() - t0:.0f} s: "
          f"copilot active {100 * stats.active / max(stats.steps, 1):.1f}% of steps, "
          f"outside the safe set {100 * stats.unsafe / max(stats.steps, 1):.1f}%; saved {args.out}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
