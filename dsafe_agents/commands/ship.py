"""Export trained models as the package's shipped defaults (half precision) with their configuration and manifest.

Writes ``evaluator.pt``, ``copilot.pt`` (float16 payloads, loaded back into float32 weights), their few-step
student ``evaluator_student.pt`` when given (``dsafe train student``),
``bicycle.json``, the check's learned surrogate ``recovery_surrogate.pt`` when given, ``config.json`` (the
shared-autonomy configuration the models ship with: the current
shipped one, with ``--config`` and ``--set`` on top, e.g. the ``config.json`` of ``dsafe
calibrate-trigger``) and ``manifest.json`` into ``--out`` (default: the package's
``dsafe_agents/defaults``), replacing each file atomically. ``--run`` takes everything from one
``dsafe pipeline`` run folder (its models, surrogate, calibrated trigger) and copies its manifest
(command, seeds, data sizes, code revisions, wall times, metrics) in.
"""

from __future__ import annotations

import argparse
from pathlib import Path

from dsafe_agents.commands._common import add_config_arguments, resolve_config, usage_error


def add_arguments(parser: argparse.ArgumentParser) -> None:
    from dsafe_agents.shipped import DEFAULTS_DIR

    parser.add_argument("--run", type=Path, default=None,
                        help="a `dsafe pipeline` run folder: ships its models, surrogate, trigger and manifest")
    parser.add_argument("--evaluator", type=Path, default=None, help="evaluator checkpoint (default: the run's)")
    parser.add_argument("--copilot", type=Path, default=None, help="copilot checkpoint (default: the run's)")
    parser.add_argument("--dynamics", type=Path, default=None,
                        help="fitted bicycle-model JSON (default: the run's)")
    parser.add_argument("--evaluator-student", type=Path, default=None,
                        help="a few-step student of the evaluator (`dsafe train student`), shipped as "
                             "evaluator_student.pt (default: the run's evaluator_student/student.pt, if it has one)")
    parser.add_argument("--recovery-surrogate", type=Path, default=None,
                        help="the recoverability check's learned surrogate (`dsafe fit-recovery-surrogate`), shipped "
                             "as recovery_surrogate.pt (default: the run's recovery_surrogate.pt, if it has one)")
    add_config_arguments(parser)
    parser.add_argument("--out", type=Path, default=DEFAULTS_DIR,
                        help="the folder to write (default: the package's dsafe_agents/defaults)")
    parser.add_argument("--built-by", default="",
                        help="the command that trained the models, for the manifest (default: the run's command)")
    parser.add_argument("--metrics", type=Path, nargs="*", default=[],
                        help="metric files to copy into the manifest (JSON or Markdown)")


def run(args: argparse.Namespace) -> int:
    import json

    import torch

    from dsafe_agents.evaluation.shipping import ship

    torch.set_num_threads(1)
    pipeline = None
    if args.run is not None:
        try:
            pipeline = json.loads((args.run / "manifest.json").read_text())
        except (OSError, ValueError) as e:
            raise usage_error("ship", f"--run {args.run}: no readable pipeline manifest.json ({e})") from e
        args.evaluator = args.evaluator or args.run / "evaluator" / "evaluator.pt"
        args.copilot = args.copilot or args.run / "copilot" / "copilot.pt"
        args.dynamics = args.dynamics or args.run / "bicycle.json"
        found = args.run / "evaluator_student" / "student.pt"
        if args.evaluator_student is None and found.exists():
            args.evaluator_student = found
        found = args.run / "recovery_surrogate.pt"
        if args.recovery_surrogate is None and found.exists():
            args.recovery_surrogate = found
        calibrated = args.run / "trigger" / "config.json"
        if args.config is None and calibrated.exists():
            args.config = calibrated
        args.built_by = args.built_by or pipeline.get("command", "")
    for name in ("evaluator", "copilot", "dynamics"):
        if getattr(args, name) is None:
            raise usage_error("ship", f"pass --run or --{name}")
    config = resolve_config(args, "ship")
    metrics = {p.name: json.loads(p.read_text()) if p.suffix == ".json" else p.read_text() for p in args.metrics}
    try:
        manifest = ship(args.out, evaluator=args.evaluator, copilot=args.copilot, dynamics=args.dynamics,
                        config=config, built_by=args.built_by, metrics=metrics, pipeline=pipeline,
                        students={} if args.evaluator_student is None else {"evaluator": args.evaluator_student},
                        recovery_surrogate=args.recovery_surrogate)
    except (ValueError, FileNotFoundError) as e:
        raise usage_error("ship", e) from e
    print(json.dumps({k: manifest[k] for k in ("files", "total_bytes", "quick_check")}, indent=1))
    print(f"wrote {args.out}")
    return 0
