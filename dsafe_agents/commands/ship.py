"""Export trained models as the package's shipped defaults (half precision) with a manifest.

Writes ``evaluator.pt``, ``copilot.pt`` (float16 payloads, loaded back into
float32 weights), ``bicycle.json``, ``trigger.json`` (the calibrated risk
trigger) and ``manifest.json`` into ``--out`` (default: the package's
``dsafe_agents/defaults``), replacing each file atomically. ``--run`` takes
everything from one ``dsafe pipeline`` run folder and copies its manifest
(command, seeds, data sizes, code revisions, wall times, metrics) in.
"""

from __future__ import annotations

import argparse
from pathlib import Path


def add_arguments(parser: argparse.ArgumentParser) -> None:
    from dsafe_agents.defaults import DEFAULTS_DIR

    parser.add_argument("--run", type=Path, default=None,
                        help="a `dsafe pipeline` run folder: ships its models, surrogate, trigger and manifest")
    parser.add_argument("--evaluator", type=Path, default=None, help="evaluator checkpoint")
    parser.add_argument("--copilot", type=Path, default=None, help="copilot checkpoint")
    parser.add_argument("--dynamics", type=Path, default=None, help="fitted bicycle-model JSON")
    parser.add_argument("--trigger", type=Path, default=None, help="trigger.json of `dsafe calibrate-trigger`")
    parser.add_argument("--out", type=Path, default=DEFAULTS_DIR, help="defaults folder")
    parser.add_argument("--built-by", default="", help="the command that trained the models (for the manifest)")
    parser.add_argument("--metrics", type=Path, nargs="*", default=[],
                        help="metric files to copy into the manifest (JSON or Markdown)")


def run(args: argparse.Namespace) -> int:
    import json
    import shutil

    import torch

    from dsafe_agents.copilot import Copilot
    from dsafe_agents.defaults import code_revision, half_precision, quick_check, sha256, write_manifest
    from dsafe_agents.dynamics import BicycleModel
    from dsafe_agents.evaluation.trigger_calibration import load_trigger
    from dsafe_agents.evaluator import Evaluator
    from dsafe_agents.models.checkpoint import save_checkpoint

    torch.set_num_threads(1)
    pipeline = None
    if args.run is not None:
        try:
            pipeline = json.loads((args.run / "manifest.json").read_text())
        except (OSError, ValueError) as e:
            raise SystemExit(f"--run {args.run}: no readable pipeline manifest.json ({e})") from e
        args.evaluator = args.evaluator or args.run / "evaluator" / "evaluator.pt"
        args.copilot = args.copilot or args.run / "copilot" / "copilot.pt"
        args.dynamics = args.dynamics or args.run / "bicycle.json"
        args.trigger = args.trigger or args.run / "trigger" / "trigger.json"
        args.built_by = args.built_by or pipeline.get("command", "")
    for name in ("evaluator", "copilot", "dynamics"):
        if getattr(args, name) is None:
            raise SystemExit(f"dsafe ship: pass --run or --{name}")
    ev, cp = Evaluator.load(args.evaluator), Copilot.load(args.copilot)
    trigger = None
    if args.trigger is not None:
        try:
            trigger = load_trigger(args.trigger)
        except ValueError as e:
            raise SystemExit(f"--trigger {e}") from e
    BicycleModel.load(args.dynamics)  # refuse a bad surrogate file before writing anything
    args.out.mkdir(parents=True, exist_ok=True)
    files = {}
    for name, model, src in (("evaluator.pt", ev, args.evaluator), ("copilot.pt", cp, args.copilot)):
        dst = save_checkpoint(half_precision(model.to_payload()), args.out / name)
        files[name] = {"source": str(src), "bytes": dst.stat().st_size, "sha256": sha256(dst)}
    tmp = args.out / ".bicycle.json.tmp"
    shutil.copyfile(args.dynamics, tmp)
    tmp.replace(args.out / "bicycle.json")
    files["bicycle.json"] = {"source": str(args.dynamics), "bytes": (args.out / "bicycle.json").stat().st_size,
                             "sha256": sha256(args.out / "bicycle.json")}
    if trigger is not None:
        tmp = args.out / ".trigger.json.tmp"
        tmp.write_text(json.dumps(trigger, indent=1))
        tmp.replace(args.out / "trigger.json")
        files["trigger.json"] = {"source": str(args.trigger), "bytes": (args.out / "trigger.json").stat().st_size,
                                 "sha256": sha256(args.out / "trigger.json")}
    # the check runs on the exported (half-precision) files, as a user loads them
    shipped = (Evaluator.load(args.out / "evaluator.pt"), Copilot.load(args.out / "copilot.pt"),
               BicycleModel.load(args.out / "bicycle.json"))
    rev = code_revision()
    metrics = {}
    for p in args.metrics:
        metrics[p.name] = json.loads(p.read_text()) if p.suffix == ".json" else p.read_text()
    manifest = {
        "built_by": args.built_by, "code_revision": rev, "files": files,
        "total_bytes": sum(f["bytes"] for f in files.values()),
        "evaluator_train_info": ev.train_info, "copilot_train_info": cp.train_info,
        "metrics": metrics, "quick_check": quick_check(*shipped),
    }
    if trigger is not None:
        manifest["trigger"] = trigger["setting"]
    if pipeline is not None:
        manifest["pipeline"] = pipeline
    write_manifest(args.out / "manifest.json", manifest)
    print(json.dumps({k: manifest[k] for k in ("files", "total_bytes", "quick_check")}, indent=1))
    print(f"wrote {args.out}")
    return 0
