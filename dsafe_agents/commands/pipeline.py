"""Rebuild everything from scratch: datasets, encoder, surrogate, evaluator, copilot, their metrics, the benchmark.

Stages (each skipped when its output exists and loads, so an interrupted run
resumes where it stopped; ``dsafe_agents/evaluation/pipeline.py``):

1. ``data/copilot.zarr``: D_copilot, styled-expert demonstrations (``expert:styled``: a driving style
   drawn per episode, ``dsafe_agents/drivers/styled.py``), curated (``--only-safe``);
2. ``data/eval.zarr``: D_eval, a mix of human presets (``aggressive`` is held
   out of it, so the benchmark measures a human the evaluator never saw);
3. ``encoder/encoder.pt``: the visual autoencoder on both datasets;
4. ``bicycle.json``: the surrogate F_hat fitted on both datasets, and ``recovery_surrogate.pt``: the recovery
   check's learned surrogate on drives with recovery manoeuvres mixed in (track seeds 3000+);
5. ``copilot/copilot.pt`` and ``evaluator/evaluator.pt``;
6. ``eval/``: component metrics (minADE/minAOE, rollout safety);
7. ``trigger/``: the trigger calibrated in closed loop on validation drives with the run's models
   (as ``dsafe calibrate-trigger``, track seeds 50000+);
8. ``drives/``: every driver alone and assisted with that trigger on unseen track seeds (100000+),
   the primary table;
9. ``handover/``: Table III on the same seeds with that trigger;
10. ``handover_forced/``: the same episodes handed over 0.4 s before the unassisted human fails
   (as ``dsafe benchmark --forced-lead``): the handover mechanisms under imminent danger.

``--budget quick`` shrinks every stage (a smoke test, minutes); ``--budget default`` is
what the shipped models were built with. ``manifest.json`` records the
command, sizes, seeds, code revision, wall times and the measured metrics.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from dsafe_agents.commands._common import usage_error


def add_arguments(parser: argparse.ArgumentParser) -> None:
    from dsafe_agents.evaluation.pipeline import SIZES, PipelineConfig

    parser.add_argument("--out", type=Path, required=True, help="run folder (created; resumed if it exists)")
    parser.add_argument("--budget", choices=sorted(SIZES), default=PipelineConfig.size,
                        help="the size of every stage: quick (a smoke test) or default (the shipped models')")
    parser.add_argument("--seed", type=int, default=PipelineConfig.seed, help="base seed of collection and training")
    parser.add_argument("--workers", type=int, default=PipelineConfig.workers,
                        help="worker processes of the collections, the calibration and the benchmark")
    parser.add_argument("--skip-benchmark", action="store_true", help="stop after the trigger calibration")
    parser.add_argument("--device", default=PipelineConfig.device, metavar="{auto,cpu,cuda,cuda:N}",
                        help="where the encoder and the policies train (auto: the GPU where torch sees one)")


def run(args: argparse.Namespace) -> int:
    from dsafe_agents.evaluation.pipeline import PipelineConfig, StageError, run_pipeline

    try:
        config = PipelineConfig(out=args.out, size=args.budget, seed=args.seed,
                                workers=args.workers, skip_benchmark=args.skip_benchmark, device=args.device)
    except ValueError as e:
        raise usage_error("pipeline", e) from e
    try:
        manifest = run_pipeline(config)
    except StageError as e:
        print(f"dsafe pipeline: error: {e}", file=sys.stderr)
        return 1
    print(f"[pipeline] done: {args.out} (manifest.json)")
    for name, stage in manifest["stages"].items():
        print(f"  {name:22s} {stage['wall_s']:8.1f} s")
    return 0
