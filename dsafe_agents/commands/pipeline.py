"""Rebuild everything from scratch: datasets, encoder, surrogate, evaluator, copilot, their metrics, the benchmark.

Stages (each skipped when its output exists and loads, so an interrupted run
resumes where it stopped):

1. ``data/copilot.zarr``: D_copilot, styled-expert demonstrations (``expert:styled``: a driving style
   drawn per episode, ``dsafe_agents/drivers/styled.py``), curated (``--only-safe``);
2. ``data/eval.zarr``: D_eval, a mix of human presets (``aggressive`` is held
   out of it, so the benchmark measures a human the evaluator never saw);
3. ``encoder/encoder.pt``: the visual autoencoder on both datasets;
4. ``bicycle.json``: the surrogate F_hat fitted on both datasets;
5. ``copilot/copilot.pt`` and ``evaluator/evaluator.pt``;
6. ``eval/``: component metrics (minADE/minAOE, rollout safety);
7. ``trigger/trigger.json``: the risk trigger calibrated on unassisted validation drives
   (``dsafe calibrate-trigger``, track seeds 50000+);
8. ``handover/``: the handover benchmark on unseen track seeds (100000+) with that trigger;
9. ``handover_forced/``: the same episodes handed over ``FORCED_LEAD`` seconds before the unassisted
   human fails (``dsafe benchmark --forced-lead``): the handover mechanisms under imminent danger.

``--quick`` shrinks every stage (a smoke test, minutes); the default size is
what the shipped models were built with. ``manifest.json`` records the
command, sizes, seeds, code revision, wall times and the measured metrics.
"""

from __future__ import annotations

import argparse
from pathlib import Path

SIZES = {
    # episodes of D_copilot / D_eval, encoder / policy optimiser steps, benchmark episodes per human
    "quick": dict(copilot_eps=6, eval_eps=8, encoder_steps=150, policy_steps=200, bench_eps=2, bench_steps=250,
                  max_images=3000, eval_windows=32, calib_eps=1, calib_steps=120),
    "default": dict(copilot_eps=150, eval_eps=120, encoder_steps=2000, policy_steps=8000, bench_eps=20,
                    bench_steps=600, max_images=20000, eval_windows=200, calib_eps=12, calib_steps=600),
}
COPILOT_DRIVER = "expert:styled"  # the expert with a driving style drawn per episode (a broad D_copilot)
EVAL_HUMANS = ("human:careful", "human:average", "human:novice", "human:distracted")
BENCH_HUMANS = "distracted,aggressive,novice"
FORCED_LEAD = 0.4  # s: the handover-under-imminent-danger table hands over this long before the unassisted failure


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--out", type=Path, required=True, help="run folder (created; resumed if it exists)")
    parser.add_argument("--quick", action="store_true", help="the small smoke-test size")
    parser.add_argument("--seed", type=int, default=0, help="base seed of collection and training")
    parser.add_argument("--workers", type=int, default=2, help="benchmark worker processes")
    parser.add_argument("--skip-benchmark", action="store_true", help="stop after the component metrics")


def _valid(path: Path, loader) -> bool:
    if not path.exists():
        return False
    try:
        loader(path)
        return True
    except (ValueError, OSError, RuntimeError):
        return False


def run(args: argparse.Namespace) -> int:
    import json
    import time

    from dsafe_agents.cli import main as dsafe
    from dsafe_agents.evaluation.shipping import code_revision

    size = SIZES["quick" if args.quick else "default"]
    out: Path = args.out
    out.mkdir(parents=True, exist_ok=True)
    manifest_path = out / "manifest.json"
    manifest = json.loads(manifest_path.read_text()) if manifest_path.exists() else {"stages": {}}
    manifest.update(
        command=f"dsafe pipeline --out {out}" + (" --quick" if args.quick else "") + f" --seed {args.seed}",
        size=size, seed=args.seed,
    )
    manifest["code_revision"] = code_revision()

    def save_manifest() -> None:
        tmp = manifest_path.with_suffix(".tmp")
        tmp.write_text(json.dumps(manifest, indent=1, default=str))
        tmp.replace(manifest_path)

    def stage(name: str, done: bool, argv: list[str]) -> None:
        if done:
            print(f"[pipeline] {name}: output exists, skipped")
            return
        print(f"[pipeline] {name}: dsafe {' '.join(argv)}")
        t = time.perf_counter()
        rc = dsafe(argv)
        if rc != 0:
            raise SystemExit(f"[pipeline] stage {name} failed with exit code {rc}")
        manifest["stages"][name] = {"argv": argv, "wall_s": round(time.perf_counter() - t, 1),
                                    "code_revision": manifest["code_revision"]}
        save_manifest()

    from dsafe_agents.copilot import Copilot
    from dsafe_agents.data.store import open_store
    from dsafe_agents.evaluator import Evaluator
    from dsafe_agents.models.encoder import VisualAutoencoder
    from dsafe_agents.surrogate import BicycleModel

    s = args.seed
    cop, evd = out / "data" / "copilot.zarr", out / "data" / "eval.zarr"

    def has_episodes(n: int):
        def check(p: Path) -> None:
            if open_store(p)["meta/episode_ends"].shape[0] < n:
                raise ValueError(f"{p}: fewer than {n} episodes")

        return check

    stage("collect D_copilot", _valid(cop, has_episodes(size["copilot_eps"])),
          ["collect", "--driver", COPILOT_DRIVER, "--episodes", str(size["copilot_eps"]), "--only-safe",
           "--seed", str(1000 + s), "--out", str(cop)])
    stage("collect D_eval", _valid(evd, has_episodes(size["eval_eps"])),
          ["collect", "--driver", *EVAL_HUMANS, "--episodes", str(size["eval_eps"]), "--seed", str(2000 + s),
           "--out", str(evd)])
    enc = out / "encoder" / "encoder.pt"
    stage("train encoder", _valid(enc, VisualAutoencoder.load),
          ["train", "encoder", "--data", str(cop), str(evd), "--out", str(enc.parent), "--steps",
           str(size["encoder_steps"]), "--max-images", str(size["max_images"]), "--seed", str(s), "--no-progress"])
    dyn = out / "bicycle.json"
    stage("fit dynamics", _valid(dyn, BicycleModel.load),
          ["fit-dynamics", "--data", str(cop), str(evd), "--out", str(dyn), "--seed", str(s), "--no-progress"])
    cache = out / "latent_cache"
    for kind, data, loader in (("copilot", cop, Copilot.load), ("evaluator", evd, Evaluator.load)):
        ckpt = out / kind / f"{kind}.pt"
        stage(f"train {kind}", _valid(ckpt, loader),
              ["train", kind, "--data", str(data), "--encoder", str(enc), "--out", str(ckpt.parent), "--steps",
               str(size["policy_steps"]), "--seed", str(s), "--latent-cache", str(cache), "--no-progress"])
    for kind, data in (("evaluator", evd), ("copilot", cop)):
        metrics = out / "eval" / f"eval_{kind}.json"
        stage(f"eval {kind}", metrics.exists(),
              ["eval", kind, "--checkpoint", str(out / kind / f"{kind}.pt"), "--data", str(data), "--dynamics",
               str(dyn), "--windows", str(size["eval_windows"]), "--latent-cache", str(cache),
               "--out", str(metrics.parent), "--no-progress"])
        manifest.setdefault("metrics", {})[kind] = json.loads(metrics.read_text())
    sampler: list[str] = []
    trig = out / "trigger" / "trigger.json"
    stage("calibrate trigger", trig.exists(),
          ["calibrate-trigger", "--out", str(trig.parent), "--evaluator", str(out / "evaluator" / "evaluator.pt"),
           "--dynamics", str(dyn), "--episodes", str(size["calib_eps"]), "--max-steps", str(size["calib_steps"]),
           "--workers", str(args.workers), "--no-progress", *sampler])
    calibrated = json.loads(trig.read_text())
    manifest.setdefault("metrics", {})["trigger"] = {"setting": calibrated["setting"], **calibrated["scores"]}
    if not args.skip_benchmark:
        common = ["benchmark", "--episodes", str(size["bench_eps"]), "--humans", BENCH_HUMANS, "--methods", "all",
                  "--evaluator", str(out / "evaluator" / "evaluator.pt"),
                  "--copilot", str(out / "copilot" / "copilot.pt"),
                  "--dynamics", str(dyn), "--max-steps", str(size["bench_steps"]), "--workers", str(args.workers),
                  *sampler]
        for name, folder, key, extra in (
            ("handover benchmark", "handover", "table_iii", ["--config", str(trig.parent / "config.json")]),
            ("handover benchmark, forced lead", "handover_forced", "table_iii_forced_lead",
             ["--forced-lead", str(FORCED_LEAD), "--no-figures"]),
        ):
            table = out / folder / "table_iii.md"
            stage(name, table.exists(), [*common, *extra, "--out", str(table.parent)])
            manifest.setdefault("metrics", {})[key] = table.read_text()
    for name, p in (("copilot", cop), ("eval", evd)):
        root = open_store(p)
        manifest.setdefault("data", {})[name] = {"episodes": root["meta/episode_ends"].shape[0],
                                                "steps": int(root["meta/episode_ends"][-1])}
    save_manifest()
    print(f"[pipeline] done: {out} (manifest.json)")
    walls = {k: v["wall_s"] for k, v in manifest["stages"].items()}
    for k, v in walls.items():
        print(f"  {k:22s} {v:8.1f} s")
    return 0
