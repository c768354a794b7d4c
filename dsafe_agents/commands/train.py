"""Train the visual encoder, the evaluator or the copilot on demonstration stores (Sec. II-C, II-G).

``dsafe train encoder --data data/eval.zarr data/copilot.zarr --out runs/encoder``
trains the autoencoder (MSE), reports the held-out reconstruction MSE and saves
``encoder.pt`` and ``reconstructions.png``. ``dsafe train evaluator --data
data/eval.zarr --encoder runs/encoder/encoder.pt --out runs/evaluator`` (and
``copilot`` on ``data/copilot.zarr``) precomputes the visual latents once
(cached under ``--latent-cache``), trains the diffusion policy by
ε-prediction with AdamW, cosine LR with warm-up and EMA, validates on held-out
episodes and saves ``evaluator.pt`` / ``copilot.pt`` (EMA weights, config,
normalisation, the embedded encoder) with ``metrics.json`` and ``loss.png``.

Training resumes: every ``--checkpoint-every`` steps, and when interrupted (Ctrl-C, SIGTERM),
the full training state goes to ``--out/train_state.pt`` (atomic). The same command run again
into the same ``--out`` continues from it and ends on the same weights as a run never stopped;
a different data, model or optimisation setting is refused, naming the field (``--restart``
starts over). The state file is removed once the final checkpoint is written.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path


def _common(p: argparse.ArgumentParser, steps: int, batch: int, lr: float) -> None:
    from dsafe_agents.training.resume import DEFAULT_EVERY

    p.add_argument("--out", type=Path, required=True, help="run folder (created)")
    p.add_argument("--steps", type=int, default=steps, help="optimiser steps")
    p.add_argument("--batch-size", type=int, default=batch, help="batch size")
    p.add_argument("--lr", type=float, default=lr, help="peak AdamW learning rate")
    p.add_argument("--warmup-steps", type=int, default=100, help="linear warm-up steps")
    p.add_argument("--val-fraction", type=float, default=0.1, help="fraction of episodes held out")
    p.add_argument("--val-every", type=int, default=500, help="steps between validations")
    p.add_argument("--keep-best", action="store_true",
                   help="(policies) save the EMA weights of the best validation loss, not the last ones")
    p.add_argument("--seed", type=int, default=0, help="seed of the split, the initialisation and the noise")
    p.add_argument("--threads", type=int, default=1, help="torch threads (1 is fastest for these small models)")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    p.add_argument("--checkpoint-every", type=int, default=DEFAULT_EVERY,
                   help="steps between saves of the training state into --out/train_state.pt (0: only at an "
                        "interrupt and after the last step)")
    group = p.add_mutually_exclusive_group()
    group.add_argument("--resume", action="store_true",
                       help="continue from --out/train_state.pt, and fail if there is none (without --resume or "
                            "--restart a saved state is continued if there is one)")
    group.add_argument("--restart", action="store_true",
                       help="start over, replacing a saved training state in --out")


def add_arguments(parser: argparse.ArgumentParser) -> None:
    from dsafe_agents.baselines.cli import add_model_arguments

    sub = parser.add_subparsers(dest="model", metavar="MODEL", required=True)
    enc = sub.add_parser("encoder", help="the visual autoencoder (MSE reconstruction)",
                         formatter_class=argparse.ArgumentDefaultsHelpFormatter)
    enc.add_argument("--data", type=Path, nargs="+", required=True, help="demonstration store(s)")
    enc.add_argument("--max-images", type=int, default=20000, help="training images (evenly spaced rows)")
    enc.add_argument("--latent-dim", type=int, default=128, help="size of z")
    enc.add_argument("--obstacle-weight", type=float, default=30.0,
                     help="weight of obstacle pixels in the MSE (1: plain MSE); keeps the small obstacles in z")
    _common(enc, steps=1500, batch=64, lr=1e-3)
    for kind in ("evaluator", "copilot"):
        p = sub.add_parser(kind, help=f"the {kind} diffusion policy",
                           formatter_class=argparse.ArgumentDefaultsHelpFormatter)
        p.add_argument("--data", type=Path, required=True, help="demonstration store")
        p.add_argument("--encoder", type=Path, default=None, help="encoder.pt (required unless --no-vision)")
        p.add_argument("--t-obs", type=int, default=20 if kind == "evaluator" else 10, help="observation window")
        p.add_argument("--t-pred", type=int, default=30 if kind == "evaluator" else 15, help="plan horizon")
        p.add_argument("--no-position", action="store_true", help="ablation: drop the position p from the state")
        p.add_argument("--no-vision", action="store_true", help="ablation: no visual latent z")
        if kind == "evaluator":
            p.add_argument("--no-action-history", action="store_true", help="ablation: no past human actions")
        p.add_argument("--channels", type=int, nargs="+", default=[32, 64], help="U-Net channels per level")
        add_model_arguments(p)  # --model diffusion|lstm_gmm|bet (issue 7 baselines)
        p.add_argument("--latent-cache", type=Path, default=Path("runs/latent_cache"),
                       help="folder for the precomputed latents of a store")
        _common(p, steps=3000, batch=256, lr=3e-3)


def _loss_plot(hist: dict, path: Path, title: str, key_val: str = "val_loss") -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(6, 4))
    tr = hist["train_loss"]
    ax.plot([s for s, _ in tr], [v for _, v in tr], label="train")
    if hist.get(key_val):
        ax.plot([s for s, _ in hist[key_val]], [v for _, v in hist[key_val]], "o-", label="validation (EMA)")
    ax.set_xlabel("step")
    ax.set_ylabel("loss")
    ax.set_yscale("log")
    ax.set_title(title)
    ax.legend()
    fig.tight_layout()
    fig.savefig(path, dpi=90)
    plt.close(fig)


def _write_json(obj: dict, path: Path) -> None:
    import os
    import tempfile

    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=".tmp")
    with os.fdopen(fd, "w") as f:
        json.dump(obj, f, indent=2, default=lambda o: o.tolist() if hasattr(o, "tolist") else str(o))
    os.chmod(tmp, 0o644)  # mkstemp creates 0600; a checkpoint is an ordinary file
    os.replace(tmp, path)


def _train_config(args: argparse.Namespace):
    from dsafe_agents.training import TrainConfig

    try:
        return TrainConfig(steps=args.steps, batch_size=args.batch_size, lr=args.lr, warmup_steps=args.warmup_steps,
                           val_every=args.val_every, seed=args.seed, progress=not args.no_progress,
                           keep_best=args.keep_best)
    except ValueError as e:
        raise SystemExit(f"bad training option: {e}") from e


def _checkpoint(args: argparse.Namespace, run: dict):
    """The training state's place in ``--out``, with the command's own part of the run's identity."""
    from dsafe_agents.training import TrainCheckpoint
    from dsafe_agents.training.resume import TRAIN_STATE_FILE

    try:
        return TrainCheckpoint(args.out / TRAIN_STATE_FILE, every=args.checkpoint_every, run=run,
                               resume=not args.restart)
    except ValueError as e:
        raise SystemExit(f"bad training option --checkpoint-every: {e}") from e


def _fit(train, checkpoint, *fit_args, **fit_kw):
    """``train(*fit_args, checkpoint=checkpoint, **fit_kw)``, with a saved state of another run as a usage error."""
    from dsafe_agents.training.resume import ResumeError

    try:
        return train(*fit_args, checkpoint=checkpoint, **fit_kw)
    except ResumeError as e:
        raise SystemExit(f"dsafe train: {e}; --restart starts over, replacing it") from e


def _run_encoder(args: argparse.Namespace) -> int:
    import numpy as np
    import torch

    from dsafe_agents.data.store import episode_ranges, open_store
    from dsafe_agents.data.windows import split_episodes
    from dsafe_agents.models import EncoderConfig, VisualAutoencoder
    from dsafe_agents.training import train_encoder
    from dsafe_agents.training.loop import reconstruction_errors

    cfg = _train_config(args)
    tr_rows, va_rows = [], []
    roots = []
    for path in args.data:
        root = open_store(path)
        rng = episode_ranges(root)
        if len(rng) == 0:
            raise SystemExit(f"{path}: the store has no episodes")
        tr, va = split_episodes(len(rng), args.val_fraction, args.seed)
        roots.append(root)
        tr_rows.append(np.concatenate([np.arange(*rng[e]) for e in tr]))
        va_rows.append(np.concatenate([np.arange(*rng[e]) for e in va]) if va else np.zeros(0, int))

    def gather(rows_per_store, limit):
        total = sum(len(r) for r in rows_per_store)
        out = []
        for root, rows in zip(roots, rows_per_store, strict=True):
            k = min(len(rows), max(1, round(limit * len(rows) / max(total, 1)))) if len(rows) else 0
            if k:
                out.append(_read_rows(root["data/image"], rows[np.unique(np.linspace(0, len(rows) - 1, k).round())
                                                              .astype(int)]))
        return np.concatenate(out) if out else np.zeros((0, 96, 96, 3), np.uint8)

    print("loading images ...", flush=True)
    train_imgs = gather(tr_rows, args.max_images)
    val_imgs = gather(va_rows, max(args.max_images // 10, 256))
    print(f"{len(train_imgs)} training images, {len(val_imgs)} held-out images "
          f"({sum(len(r) for r in va_rows)} rows of held-out episodes)")
    torch.manual_seed(args.seed)
    model = VisualAutoencoder(EncoderConfig(latent_dim=args.latent_dim))
    if not args.obstacle_weight >= 1.0:
        raise SystemExit(f"bad option: --obstacle-weight must be >= 1, got {args.obstacle_weight!r}")
    ck = _checkpoint(args, {"data": [str(Path(p).resolve()) for p in args.data], "max_images": args.max_images,
                            "val_fraction": args.val_fraction})
    hist = _fit(train_encoder, ck, model, train_imgs, val_imgs if len(val_imgs) else None, cfg, args.obstacle_weight)
    errs = reconstruction_errors(model, val_imgs) if len(val_imgs) else {"mse": float("nan"),
                                                                         "obstacle_mse": float("nan")}
    val_mse = errs["mse"]
    args.out.mkdir(parents=True, exist_ok=True)
    info = {"data": [str(p) for p in args.data], **hist, "val_mse_history": hist["val_mse"], "val_mse": val_mse,
            "val_obstacle_mse": errs["obstacle_mse"]}
    model.save(args.out / "encoder.pt", {k: v for k, v in info.items() if k not in ("train_loss",)})
    _recon_figure(model, val_imgs if len(val_imgs) else train_imgs, args.out / "reconstructions.png", val_mse)
    _loss_plot({"train_loss": hist["train_loss"], "val_loss": hist["val_mse"]}, args.out / "loss.png",
               "visual autoencoder (MSE)")
    _write_json(info, args.out / "metrics.json")
    ck.discard()
    print(f"held-out reconstruction MSE {val_mse:.5f} (pixels in [0, 1]), on obstacle pixels "
          f"{errs['obstacle_mse']:.5f}; train wall {hist['wall_s']:.0f} s")
    print(f"wrote {args.out / 'encoder.pt'}, {args.out / 'reconstructions.png'}")
    return 0


def _read_rows(arr, rows, slab: int = 4096):
    """``arr[rows]`` for sorted rows of a Zarr array, read slab by slab (one pass, bounded memory)."""
    import numpy as np

    out = []
    for s in range(0, int(rows[-1]) + 1, slab):
        m = rows[(rows >= s) & (rows < s + slab)]
        if len(m):
            out.append(np.asarray(arr[s : int(m[-1]) + 1])[m - s])
    return np.concatenate(out)


def _recon_figure(model, images, path: Path, mse: float, n: int = 8) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    import numpy as np
    import torch

    from dsafe_agents.models.encoder import images_to_tensor

    idx = np.linspace(0, len(images) - 1, n).round().astype(int)
    x = images_to_tensor(images[idx])
    with torch.no_grad():
        rec = model(x).permute(0, 2, 3, 1).numpy()
    fig, axes = plt.subplots(2, n, figsize=(1.6 * n, 3.6))
    for j in range(n):
        axes[0, j].imshow(images[idx[j]])
        axes[1, j].imshow(np.clip(rec[j], 0, 1))
        for a in axes[:, j]:
            a.axis("off")
    axes[0, 0].set_title("original", fontsize=8, loc="left")
    axes[1, 0].set_title("reconstruction", fontsize=8, loc="left")
    fig.suptitle(f"visual autoencoder on held-out episodes (MSE {mse:.4f})", fontsize=9)
    fig.tight_layout()
    fig.savefig(path, dpi=90)
    plt.close(fig)


def _run_policy(args: argparse.Namespace) -> int:
    import torch

    from dsafe_agents.copilot import Copilot, CopilotConfig
    from dsafe_agents.data.store import episode_ranges, open_store
    from dsafe_agents.data.windows import WindowDataset, split_episodes
    from dsafe_agents.diffusion import UNetConfig
    from dsafe_agents.evaluator import Evaluator, EvaluatorConfig
    from dsafe_agents.models import VisualAutoencoder
    from dsafe_agents.training import WindowTensors, train_policy
    from dsafe_agents.training.data import encoder_fingerprint, store_latents

    cfg = _train_config(args)
    use_vision = not args.no_vision
    if use_vision and args.encoder is None:
        raise SystemExit("--encoder is required (or pass --no-vision)")
    encoder = VisualAutoencoder.load(args.encoder) if use_vision else None
    cls, ccls = (Evaluator, EvaluatorConfig) if args.model == "evaluator" else (Copilot, CopilotConfig)
    extra = {"use_action_history": not args.no_action_history} if args.model == "evaluator" else {}
    try:
        pcfg = ccls(t_obs=args.t_obs, t_pred=args.t_pred, use_position=not args.no_position, use_vision=use_vision,
                    latent_dim=encoder.config.latent_dim if encoder else 128,
                    unet=UNetConfig(channels=tuple(args.channels)), **extra)
    except ValueError as e:
        raise SystemExit(f"bad model option: {e}") from e
    root = open_store(args.data)
    n_ep = len(episode_ranges(root))
    if n_ep == 0:
        raise SystemExit(f"{args.data}: the store has no episodes")
    train_eps, val_eps = split_episodes(n_ep, args.val_fraction, args.seed)
    latents = None
    if use_vision:
        latents = store_latents(encoder, root, args.data, args.latent_cache, not args.no_progress)
    prog = not args.no_progress
    train = WindowTensors.from_items(WindowDataset(root, pcfg.t_obs, pcfg.t_pred, train_eps, latents), prog, "train")
    val = WindowTensors.from_items(WindowDataset(root, pcfg.t_obs, pcfg.t_pred, val_eps, latents), prog, "val") \
        if val_eps else None
    print(f"{args.model}: {len(train)} training windows from {len(train_eps)} episodes, "
          f"{0 if val is None else len(val)} validation windows from {len(val_eps)} episodes")
    ck = _checkpoint(args, {"data": str(Path(args.data).resolve()), "backbone": args.backbone,
                            "encoder": None if encoder is None else encoder_fingerprint(encoder),
                            "val_fraction": args.val_fraction, "train_episodes": train_eps, "val_episodes": val_eps})
    torch.manual_seed(args.seed)
    if args.backbone == "diffusion":
        policy = cls(pcfg, encoder=encoder)
        hist = _fit(train_policy, ck, policy, train, val, cfg)
    else:  # a Sec. IV-B baseline with the same role, windows and switches
        from dsafe_agents.baselines import train_baseline
        from dsafe_agents.baselines.cli import baseline_from_policy_config

        try:
            policy = baseline_from_policy_config(args.backbone, args.model, pcfg, encoder, args)
        except ValueError as e:
            raise SystemExit(f"bad model option: {e}") from e
        hist = _fit(train_baseline, ck, policy, train, val, cfg)
    policy.train_info.update(data=str(args.data), train_episodes=train_eps, val_episodes=val_eps,
                             encoder=None if args.encoder is None else str(args.encoder), seed=args.seed)
    args.out.mkdir(parents=True, exist_ok=True)
    ckpt = policy.save(args.out / f"{args.model}.pt")
    loss_name = "ε-prediction loss" if args.backbone == "diffusion" else f"{policy.KIND} loss"
    _loss_plot(hist, args.out / "loss.png", f"{args.model} {loss_name}")
    _write_json({"config": policy.config.to_dict(), **policy.train_info}, args.out / "metrics.json")
    ck.discard()
    vl = hist["val_loss"][-1][1] if hist["val_loss"] else float("nan")
    print(f"final train loss {hist['train_loss'][-1][1]:.4f}, validation loss (EMA) {vl:.4f}, "
          f"wall {hist['wall_s']:.0f} s")
    print(f"wrote {ckpt}")
    return 0


def run(args: argparse.Namespace) -> int:
    import torch

    if args.threads < 1:
        raise SystemExit(f"--threads must be >= 1, got {args.threads}")
    torch.set_num_threads(args.threads)
    from dsafe_agents.training import TrainingInterrupted
    from dsafe_agents.training.resume import TRAIN_STATE_FILE

    if args.resume and not (args.out / TRAIN_STATE_FILE).is_file():
        raise SystemExit(f"--resume: no saved training state {args.out / TRAIN_STATE_FILE}")
    try:
        return _run_encoder(args) if args.model == "encoder" else _run_policy(args)
    except TrainingInterrupted as e:
        print(f"dsafe train {args.model}: {e}", file=sys.stderr)
        return 128 + e.signum
