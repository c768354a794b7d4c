"""Train the visual encoder, the evaluator, the copilot or a few-step student on demonstration stores (Sec. II-C, II-G).

``dsafe train encoder --data data/eval.zarr data/copilot.zarr --out runs/encoder``
trains the autoencoder (MSE), reports the held-out reconstruction MSE and saves
``encoder.pt`` and ``reconstructions.png``. ``dsafe train evaluator --data
data/eval.zarr --encoder runs/encoder/encoder.pt --out runs/evaluator`` (and
``copilot`` on ``data/copilot.zarr``) precomputes the visual latents once
(cached under ``--latent-cache``), trains the diffusion policy by
ε-prediction with AdamW, cosine LR with warm-up and EMA, validates on held-out
episodes and saves ``evaluator.pt`` / ``copilot.pt`` (EMA weights, config,
normalisation, the embedded encoder) with ``metrics.json`` and ``loss.png``. ``dsafe train student
--teacher runs/evaluator/evaluator.pt --data data/eval.zarr --out runs/evaluator_student`` distils a
trained evaluator or copilot into a chain of ``--student-steps`` DDIM jumps that lands where its
``--teacher-steps`` chain does (``dsafe_agents/training/distill.py``) and saves ``student.pt``.

Training resumes: every ``--checkpoint-every`` optimiser steps, and when interrupted (Ctrl-C, SIGTERM),
the full training state goes to ``--out/train_state.pt`` (atomic). The same command run again
into the same ``--out`` continues from it and ends on the same weights as a run never stopped;
a different data, model or optimisation setting is refused, naming the field (``--restart``
starts over). The state file is removed once the final checkpoint is written.
"""

from __future__ import annotations

import argparse
import dataclasses
import sys
from pathlib import Path
from typing import Any

from dsafe_agents.commands._common import add_subcommand, add_threads_argument, threads_of, usage_error


def _default(job: type, name: str) -> Any:
    """The default of one field of a training job (the flag's default)."""
    return next(f.default for f in dataclasses.fields(job) if f.name == name)


def _common(p: argparse.ArgumentParser, training: dict[str, Any]) -> None:
    from dsafe_agents.training import TrainConfig
    from dsafe_agents.training.jobs import TrainingJob

    p.add_argument("--out", type=Path, required=True, help="run folder (created)")
    p.add_argument("--train-steps", type=int, default=training["steps"], help="optimiser steps")
    p.add_argument("--batch-size", type=int, default=training["batch_size"], help="batch size")
    p.add_argument("--lr", type=float, default=training["lr"], help="peak AdamW learning rate")
    p.add_argument("--warmup-steps", type=int, default=_default(TrainConfig, "warmup_steps"),
                   help="linear warm-up steps")
    p.add_argument("--val-fraction", type=float, default=_default(TrainingJob, "val_fraction"),
                   help="fraction of episodes held out")
    p.add_argument("--val-every", type=int, default=_default(TrainConfig, "val_every"),
                   help="optimiser steps between validations")
    p.add_argument("--keep-best", action="store_true",
                   help="(policies) save the EMA weights of the best validation loss, not the last ones")
    p.add_argument("--seed", type=int, default=_default(TrainConfig, "seed"),
                   help="seed of the split, the initialisation and the noise")
    add_threads_argument(p)
    p.add_argument("--device", default=_default(TrainConfig, "device"), metavar="{auto,cpu,cuda,cuda:N}",
                   help="where the model trains (auto: the GPU where torch sees one, else the CPU)")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    p.add_argument("--checkpoint-every", type=int, default=_default(TrainingJob, "checkpoint_every"),
                   help="optimiser steps between saves of the training state into --out/train_state.pt (0: only at "
                        "an interrupt and after the last step)")
    group = p.add_mutually_exclusive_group()
    group.add_argument("--resume", action="store_true",
                       help="continue from --out/train_state.pt, and fail if there is none (without --resume or "
                            "--restart a saved state is continued if there is one)")
    group.add_argument("--restart", action="store_true",
                       help="start over, replacing a saved training state in --out")


def add_backbone_arguments(p: argparse.ArgumentParser) -> None:
    """``--model`` (stored as ``args.backbone``) and the baselines' mode counts."""
    from dsafe_agents.baselines import BETConfig, LSTMGMMConfig
    from dsafe_agents.training.jobs import BACKBONES, PolicyJob

    p.add_argument("--model", dest="backbone", choices=BACKBONES, default=_default(PolicyJob, "backbone"),
                   help="backbone: the diffusion policy or a Sec. IV-B baseline (LSTM-GMM, Behavior Transformer)")
    p.add_argument("--num-modes", type=int, default=_default(LSTMGMMConfig, "num_modes"),
                   help="LSTM-GMM: mixture components")
    p.add_argument("--num-bins", type=int, default=_default(BETConfig, "num_bins"), help="BET: k-means action bins")


def add_arguments(parser: argparse.ArgumentParser) -> None:
    from dsafe_agents.copilot import CopilotConfig
    from dsafe_agents.evaluator import EvaluatorConfig
    from dsafe_agents.training.jobs import (
        ENCODER_TRAINING,
        POLICY_TRAINING,
        STUDENT_TRAINING,
        EncoderJob,
        PolicyJob,
        StudentJob,
    )

    sub = parser.add_subparsers(dest="model", metavar="MODEL", required=True)
    enc = add_subcommand(sub, parser, "encoder", "the visual autoencoder (MSE reconstruction)",
                         "Trains the visual autoencoder on the camera images of --data, reports the held-out "
                         "reconstruction MSE and writes encoder.pt and reconstructions.png into --out.")
    enc.add_argument("--data", type=Path, nargs="+", required=True, help="demonstration store(s)")
    enc.add_argument("--max-images", type=int, default=_default(EncoderJob, "max_images"),
                     help="training images (evenly spaced rows)")
    enc.add_argument("--latent-dim", type=int, default=_default(EncoderJob, "latent_dim"), help="size of z")
    enc.add_argument("--obstacle-weight", type=float, default=_default(EncoderJob, "obstacle_weight"),
                     help="weight of obstacle pixels in the MSE (1: plain MSE); keeps the small obstacles in z")
    _common(enc, ENCODER_TRAINING)
    for kind, ccls in (("evaluator", EvaluatorConfig), ("copilot", CopilotConfig)):
        p = add_subcommand(sub, parser, kind, f"the {kind} diffusion policy",
                           f"Trains the {kind} on --data (the visual latents of --encoder precomputed once, under "
                           f"--latent-cache) and writes {kind}.pt, metrics.json and loss.png into --out; --model "
                           "trains a Sec. IV-B baseline in its place.")
        p.add_argument("--data", type=Path, required=True, help="demonstration store")
        p.add_argument("--encoder", type=Path, default=None, help="encoder.pt (required unless --no-vision)")
        p.add_argument("--t-obs", type=int, default=_default(ccls, "t_obs"), help="observation window (steps)")
        p.add_argument("--t-pred", type=int, default=_default(ccls, "t_pred"), help="plan horizon (steps)")
        p.add_argument("--no-position", action="store_true", help="ablation: drop the position p from the state")
        p.add_argument("--no-vision", action="store_true", help="ablation: no visual latent z")
        if kind == "evaluator":
            p.add_argument("--no-action-history", action="store_true", help="ablation: no past human actions")
        p.add_argument("--obs-step-dim", type=int, default=_default(ccls, "obs_step_dim"),
                       help="width of the observation encoder's per-step layer, 0 for none")
        p.add_argument("--channels", type=int, nargs="+", default=list(_default(PolicyJob, "channels")),
                       help="U-Net channels per level")
        add_backbone_arguments(p)  # --model diffusion|lstm_gmm|bet
        p.add_argument("--latent-cache", type=Path, default=_default(PolicyJob, "latent_cache"),
                       help="folder for the precomputed latents of a store")
        _common(p, POLICY_TRAINING)
    stu = add_subcommand(sub, parser, "student", "a few-step student distilled from a trained evaluator or copilot",
                         "Distils --teacher into a chain of --student-steps DDIM jumps that lands where its "
                         "--teacher-steps chain does and writes student.pt into --out.")
    stu.add_argument("--teacher", type=Path, required=True, help="the teacher's checkpoint (evaluator.pt, copilot.pt)")
    stu.add_argument("--data", type=Path, required=True, help="demonstration store (the teacher's own)")
    stu.add_argument("--student-steps", type=int, default=_default(StudentJob, "student_steps"),
                     help="DDIM jumps of the student's chain")
    stu.add_argument("--teacher-steps", type=int, default=_default(StudentJob, "teacher_steps"),
                     help="steps of the teacher's DDIM chain the student learns to land on (the shipped sampler.steps)")
    stu.add_argument("--draws", type=int, default=_default(StudentJob, "draws"),
                     help="noise draws (teacher chains) per training window")
    stu.add_argument("--latent-cache", type=Path, default=_default(StudentJob, "latent_cache"),
                     help="folder for the precomputed latents of a store")
    _common(stu, STUDENT_TRAINING)


def _train_config(args: argparse.Namespace) -> Any:
    from dsafe_agents.training import TrainConfig

    return TrainConfig(steps=args.train_steps, batch_size=args.batch_size, lr=args.lr, warmup_steps=args.warmup_steps,
                       val_every=args.val_every, seed=args.seed, progress=not args.no_progress,
                       keep_best=args.keep_best, device=args.device)


def _run_settings(args: argparse.Namespace) -> dict[str, Any]:
    """The settings every training job takes from the shared flags."""
    return {"out": args.out, "train": _train_config(args), "val_fraction": args.val_fraction,
            "checkpoint_every": args.checkpoint_every, "resume": args.resume, "restart": args.restart}


def _run_encoder(args: argparse.Namespace) -> int:
    from dsafe_agents.training.jobs import EncoderJob, train_encoder_job

    try:
        job = EncoderJob(data=tuple(args.data), max_images=args.max_images, latent_dim=args.latent_dim,
                         obstacle_weight=args.obstacle_weight, **_run_settings(args))
    except ValueError as e:
        raise usage_error("train", e) from e
    info = _train(train_encoder_job, job)
    print(f"held-out reconstruction MSE {info['val_mse']:.5f} (pixels in [0, 1]), on obstacle pixels "
          f"{info['val_obstacle_mse']:.5f}; train wall {info['wall_s']:.0f} s")
    print(f"wrote {args.out / 'encoder.pt'}, {args.out / 'reconstructions.png'}")
    return 0


def _run_policy(args: argparse.Namespace) -> int:
    from dsafe_agents.training.jobs import PolicyJob, train_policy_job

    if not args.no_vision and args.encoder is None:
        raise usage_error("train", "--encoder is required (or pass --no-vision)")
    try:
        job = PolicyJob(
            role=args.model, data=args.data, encoder=args.encoder, t_obs=args.t_obs, t_pred=args.t_pred,
            use_position=not args.no_position, use_vision=not args.no_vision,
            use_action_history=(not args.no_action_history) if args.model == "evaluator" else None,
            obs_step_dim=args.obs_step_dim, channels=tuple(args.channels), backbone=args.backbone,
            num_modes=args.num_modes, num_bins=args.num_bins,
            latent_cache=args.latent_cache, **_run_settings(args))
    except ValueError as e:
        raise usage_error("train", e) from e
    info = _train(train_policy_job, job)
    _print_losses(info, digits=4)
    print(f"wrote {job.checkpoint_path}")
    return 0


def _run_student(args: argparse.Namespace) -> int:
    from dsafe_agents.training.distill import describe
    from dsafe_agents.training.jobs import StudentJob, distill_student_job

    try:
        job = StudentJob(teacher=args.teacher, data=args.data, student_steps=args.student_steps,
                         teacher_steps=args.teacher_steps, draws=args.draws, latent_cache=args.latent_cache,
                         **_run_settings(args))
    except ValueError as e:
        raise usage_error("train", e) from e
    info = _train(distill_student_job, job)
    _print_losses(info, digits=5)
    print(describe(info["gap"]))
    print(f"wrote {job.checkpoint_path}")
    return 0


def _print_losses(info: dict[str, Any], *, digits: int) -> None:
    """The last training and validation losses of a policy run's history, and its wall time."""
    vl = info["val_loss"][-1][1] if info["val_loss"] else float("nan")
    print(f"final train loss {info['train_loss'][-1][1]:.{digits}f}, validation loss (EMA) {vl:.{digits}f}, "
          f"wall {info['wall_s']:.0f} s")


RUNS = {"encoder": _run_encoder, "student": _run_student}  # the policies' roles run _run_policy


def _train(fn: Any, job: Any) -> dict[str, Any]:
    """``fn(job)``, with bad data, a bad model option or a saved state of another run as a usage error."""
    from dsafe_agents.training.resume import ResumeError

    try:
        return fn(job)
    except ResumeError as e:
        raise usage_error("train", f"{e}; --restart starts over, replacing it") from e
    except (ValueError, FileNotFoundError) as e:
        raise usage_error("train", e) from e


def run(args: argparse.Namespace) -> int:
    import torch

    torch.set_num_threads(threads_of(args, "train"))
    from dsafe_agents.training import TrainingInterrupted

    try:
        return RUNS.get(args.model, _run_policy)(args)
    except TrainingInterrupted as e:
        print(f"dsafe train {args.model}: {e}", file=sys.stderr)
        return 128 + e.signum
