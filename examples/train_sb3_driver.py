"""Train a Stable-Baselines3 PPO agent on DSafeCarRacing-v0 for a short budget and save it as a driver.

    .venv/bin/python examples/train_sb3_driver.py --timesteps 20000 --out outputs/ppo_state.zip
    .venv/bin/python examples/train_sb3_driver.py --obs both --timesteps 20000 --out outputs/ppo_both.zip
    dsafe collect --drivers sb3:outputs/ppo_state.zip --episodes 20 --out data/rl_human.zarr

``--obs state`` trains an MLP on the (5,) state; ``--obs both`` a
MultiInputPolicy on the image and the state. An agent under-trained on
purpose (a few ten thousand steps) is a useful imperfect "human": it weaves,
stalls and leaves the road in ways the hand-written presets do not.
Episodes are capped at --max-steps to get more resets per budget.
"""

from __future__ import annotations

import argparse
import os
import sys
import time

sys.path.insert(0, os.path.join(os.path.dirname(__file__), ".."))


def make_env(obs: str, episode_steps: int, seed: int):
    import gymnasium as gym

    import dsafe_env  # noqa: F401
    from dsafe_agents.drivers.sb3 import StateObservation

    env = gym.make("DSafeCarRacing-v0", max_episode_steps=episode_steps)
    if obs == "state":
        env = StateObservation(env)
    env.reset(seed=seed)
    env.action_space.seed(seed)
    return env


def main(argv: list[str] | None = None) -> int:
    import torch
    from stable_baselines3 import PPO

    from dsafe_agents.drivers.sb3 import SB3Driver

    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--obs", choices=["state", "both"], default="state",
                   help="the policy's input: the state vector, or the state and the image")
    p.add_argument("--timesteps", type=int, default=20000, help="PPO environment steps")
    p.add_argument("--max-steps", type=int, default=300, help="step limit of an episode")
    p.add_argument("--seed", type=int, default=0, help="seed of PPO and of the tracks")
    p.add_argument("--out", default="outputs/ppo_driver.zip", help="where the trained model is saved")
    args = p.parse_args(argv)
    if args.timesteps < 64:
        raise SystemExit(f"--timesteps must be >= 64, got {args.timesteps}")
    torch.set_num_threads(1)
    env = make_env(args.obs, args.max_steps, args.seed)
    policy = "MlpPolicy" if args.obs == "state" else "MultiInputPolicy"
    model = PPO(policy, env, n_steps=min(1024, args.timesteps), batch_size=64, seed=args.seed, device="cpu",
                verbose=0)
    t0 = time.perf_counter()
    model.learn(total_timesteps=args.timesteps, progress_bar=False)
    os.makedirs(os.path.dirname(os.path.abspath(args.out)), exist_ok=True)
    model.save(args.out)
    driver = SB3Driver.load(args.out)
    print(f"trained PPO ({policy}, obs={args.obs}) for {args.timesteps} steps in {time.perf_counter() - t0:.0f} s; "
          f"saved {args.out}; loads as driver {driver.name!r} (dsafe collect --drivers sb3:{args.out})")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
