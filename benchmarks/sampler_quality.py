"""Plan quality of the strided DDIM path against the full DDPM chain, on the copilot's held-out episodes.

For every 37th window of the episodes the copilot held out in training (``train_info["val_episodes"]``,
or the store's episodes given by ``--episodes``), 8 plans are drawn with each sampler (``DDPMSampler``,
``DDIMSampler``, and the DDIM chain without its clip of ``x^0``) and their first action is compared
with the expert's.
Usage: ``python benchmarks/sampler_quality.py [--copilot ckpt] [--data data/copilot.zarr] [--sampler-steps 10]
[--episodes 5,42]``
"""

from __future__ import annotations

import argparse

import numpy as np
import torch

from dsafe_agents import SharedAutonomyConfig
from dsafe_agents.copilot import Copilot
from dsafe_agents.data.windows import WindowDataset
from dsafe_agents.diffusion.sampler import DDIMSampler, DDPMSampler

PLANS = 8  # plans drawn per window and sampler


def _indices(text: str) -> list[int]:
    try:
        return [int(i) for i in text.split(",") if i.strip()]
    except ValueError as e:
        raise argparse.ArgumentTypeError(f"expected comma-separated episode indices, got {text!r}") from e


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--copilot", default=None, help="copilot checkpoint (default: shipped)")
    parser.add_argument("--data", default="data/copilot.zarr", help="the expert store the copilot was trained on")
    parser.add_argument("--sampler-steps", type=int, default=SharedAutonomyConfig().sampler.steps,
                        help="strided reverse steps (default: the shipped sampler.steps)")
    parser.add_argument("--every", type=int, default=37, help="take every N-th window")
    parser.add_argument("--episodes", type=_indices, default=None, metavar="I[,I...]",
                        help="comma-separated episode indices of --data, as dsafe eval takes them (default: the "
                             "copilot's held-out episodes)")
    args = parser.parse_args()
    for name in ("sampler_steps", "every"):
        if getattr(args, name) < 1:
            parser.error(f"--{name.replace('_', '-')} must be >= 1, got {getattr(args, name)}")
    torch.set_num_threads(1)
    cp = Copilot.load(args.copilot) if args.copilot else Copilot.load_default()
    episodes = args.episodes or cp.train_info.get("val_episodes")
    if not episodes:
        raise SystemExit("the checkpoint records no held-out episodes (train_info['val_episodes']): pass --episodes")
    ddpm, ddim = DDPMSampler(), DDIMSampler(args.sampler_steps)
    print(f"config: {vars(args)}, episodes {episodes}")
    ds = WindowDataset(args.data, cp.config.t_obs, cp.config.t_pred, episodes=episodes, include_images=True)

    def unclipped(w, gen):
        with torch.no_grad():
            cond = cp.encode_condition(w)
            x = torch.randn((PLANS, cp.config.t_pred, 2), generator=gen)
            x0 = ddim.run(cp.eps_fn(cond), x, cp.schedule.K, cp.schedule, generator=gen, clip=False)
            return cp.unnormalize_actions(x0.clamp(-1, 1))

    samplers = (("full DDPM chain", lambda w, g: cp.sample(w, None, n=PLANS, generator=g, sampler=ddpm)),
                (f"strided DDIM, {args.sampler_steps} steps",
                 lambda w, g: cp.sample(w, None, n=PLANS, generator=g, sampler=ddim)),
                (f"strided DDIM, {args.sampler_steps} steps, no x0 clip", unclipped))
    idx = list(range(0, len(ds), args.every))
    for name, fn in samplers:
        errs = []
        for i in idx:
            item = ds[i]
            plans = fn({"state": item["state"], "image": item["image"]}, torch.Generator().manual_seed(i))
            errs.append((plans[:, 0] - item["future_action"][0]).abs().mean(0).numpy())
        e = np.mean(errs, axis=0)
        print(f"{name:38s} {len(idx)} windows: first-action error steer {e[0]:.4f}, longitudinal {e[1]:.4f}")


if __name__ == "__main__":
    main()
