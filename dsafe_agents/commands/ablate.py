"""Regenerate the component ablations and baseline comparisons (Tables I, II, IV, V; Sec. IV-B, IV-C).

``dsafe ablate --out runs/ablate_quick --budget quick`` trains, with one budget for every
variant: the visual encoder; the evaluator variants of Table I (default 20/30, w/o position,
w/o action, w/o vision, observation 15/25, prediction 25/35) on ``--eval-data``; the copilot
variants of Table II (default 10/15, w/o position, w/o vision, observation 5/15, prediction
10/20) on ``--copilot-data``; and LSTM-GMM and BET in both roles (Tables IV, V), all through
``dsafe train`` (so the same data, horizons, split, optimiser and seed). Then it measures each
with :mod:`dsafe_agents.evaluation.component_metrics` (evaluators: minADE-K / minAOE-K on the held-out
episodes of ``--eval-data``; copilots: F1 / collision / off-road by simulator execution on
``--tracks`` tracks of ``--eval-data`` × ``--trials``), and writes one JSON record per variant
under ``OUT/records/``, ``OUT/tables.md`` (the four Markdown tables) and ``OUT/ablate.json``
(config, budget, wall times). Finished stages are reused when the command is run again.
"""

from __future__ import annotations

import argparse
import json
import time
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any


@dataclass(frozen=True)
class AblationBudget:
    """Training and evaluation budget shared by every variant.

    Attributes:
        encoder_steps / encoder_images: autoencoder optimiser steps and training images.
        steps: optimiser steps of every evaluator / copilot (diffusion or baseline).
        batch_size: windows per step.
        lr: peak learning rate (AdamW, cosine with warm-up).
        channels: U-Net channels of the diffusion policies.
        eval_windows: held-out evaluator windows for minADE / minAOE.
        samples: K of minADE-K / minAOE-K.
        tracks / trials: copilot trials (Sec. IV-A: 20 tracks × 10 trials).
        val_fraction: held-out episodes of each store.
    """

    encoder_steps: int
    encoder_images: int
    steps: int
    batch_size: int
    lr: float
    channels: tuple[int, ...]
    eval_windows: int
    samples: int
    tracks: int
    trials: int
    val_fraction: float

    def __post_init__(self) -> None:
        for name in ("encoder_steps", "encoder_images", "steps", "batch_size", "eval_windows", "samples", "tracks",
                     "trials"):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, int) or v < 1:
                raise ValueError(f"budget {name} must be an integer >= 1, got {v!r}")
        if not self.lr > 0:
            raise ValueError(f"budget lr must be > 0, got {self.lr!r}")
        if not 0 < self.val_fraction < 1:
            raise ValueError(f"budget val_fraction must be in (0, 1), got {self.val_fraction!r}")


BUDGETS = {
    # sized to finish on 2 shared CPU cores well under an hour
    "quick": AblationBudget(encoder_steps=400, encoder_images=4000, steps=600, batch_size=128, lr=3e-3,
                            channels=(16, 32), eval_windows=120, samples=15, tracks=20, trials=5, val_fraction=0.2),
    "full": AblationBudget(encoder_steps=1500, encoder_images=20000, steps=3000, batch_size=256, lr=3e-3,
                           channels=(32, 64), eval_windows=200, samples=15, tracks=20, trials=10, val_fraction=0.2),
}

# (name, label, extra `dsafe train` flags, obs, pred)
EVALUATOR_VARIANTS = [
    ("default", "Ours (Dflt.)", [], 20, 30),
    ("no_position", "w/o position", ["--no-position"], 20, 30),
    ("no_action", "w/o action", ["--no-action-history"], 20, 30),
    ("no_vision", "w/o vis.", ["--no-vision"], 20, 30),
    ("obs15", "Abl. Obs 1", [], 15, 30),
    ("obs25", "Abl. Obs 2", [], 25, 30),
    ("pred25", "Abl. Pred 1", [], 20, 25),
    ("pred35", "Abl. Pred 2", [], 20, 35),
]
COPILOT_VARIANTS = [
    ("default", "Ours (Dflt.)", [], 10, 15),
    ("no_position", "w/o position", ["--no-position"], 10, 15),
    ("no_vision", "w/o vis.", ["--no-vision"], 10, 15),
    ("obs5", "Abl. Obs 1", [], 5, 15),
    ("obs15", "Abl. Obs 2", [], 15, 15),
    ("pred10", "Abl. Pred 1", [], 10, 10),
    ("pred20", "Abl. Pred 2", [], 10, 20),
]
BASELINE_ROWS = [("lstm_gmm", "LSTM-GMM"), ("bet", "BET")]
TABLES = ("1", "2", "4", "5")
OVERRIDES = {"steps": "optimiser steps", "batch_size": "batch size", "encoder_steps": "encoder steps",
             "encoder_images": "encoder images", "eval_windows": "evaluator test windows",
             "tracks": "copilot tracks", "trials": "trials per track"}


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.formatter_class = argparse.ArgumentDefaultsHelpFormatter
    parser.add_argument("--out", type=Path, required=True, help="run folder (checkpoints, records, tables.md)")
    parser.add_argument("--budget", choices=sorted(BUDGETS), default="quick", help="training/evaluation budget")
    for name, what in OVERRIDES.items():
        parser.add_argument(f"--{name.replace('_', '-')}", type=int, default=None, help=f"override the budget's {what}")
    parser.add_argument("--eval-data", type=Path, default=Path("data/eval.zarr"), help="human store (evaluator)")
    parser.add_argument("--copilot-data", type=Path, default=Path("data/copilot.zarr"), help="expert store (copilot)")
    parser.add_argument("--tables", nargs="+", choices=TABLES, default=list(TABLES), help="which tables")
    parser.add_argument("--no-guided", action="store_true",
                        help="copilot tables with unguided diffusion plans only (default: guided, and the default "
                             "copilot also unguided)")
    parser.add_argument("--dynamics", type=Path, default=None,
                        help="bicycle-model JSON of F_hat (from `dsafe fit-dynamics`) for rollouts, the certificate "
                             "check and guidance (default: BicycleModel.default())")
    parser.add_argument("--fit-dynamics", action="store_true",
                        help="first identify F_hat on both stores with `dsafe fit-dynamics` (OUT/bicycle_fitted.json) "
                             "and use it instead of --dynamics")
    parser.add_argument("--seed", type=int, default=0, help="seed of splits, initialisations and sampling")
    parser.add_argument("--no-progress", action="store_true", help="no progress bars")


def _budget(args: argparse.Namespace) -> AblationBudget:
    b = asdict(BUDGETS[args.budget])
    for k in OVERRIDES:
        if getattr(args, k) is not None:
            b[k] = getattr(args, k)
    b["channels"] = tuple(b["channels"])
    try:
        return AblationBudget(**b)
    except ValueError as e:
        raise SystemExit(str(e)) from e


def _write_json(obj: Any, path: Path) -> None:
    import os
    import tempfile

    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=".tmp")
    with os.fdopen(fd, "w") as f:
        json.dump(obj, f, indent=2, default=lambda o: o.tolist() if hasattr(o, "tolist") else str(o))
    os.replace(tmp, path)


class _Runner:
    def __init__(self, args: argparse.Namespace, budget: AblationBudget) -> None:
        self.args, self.b = args, budget
        self.out = args.out
        self.cache = self.out / "latent_cache"
        self.walls: dict[str, float] = {}
        from dsafe_agents.surrogate import BicycleModel

        if args.fit_dynamics:
            args.dynamics = self.out / "bicycle_fitted.json"
            if not args.dynamics.is_file():
                t0 = time.perf_counter()
                from dsafe_agents.cli import main

                if main(["fit-dynamics", "--data", str(args.eval_data), str(args.copilot_data), "--out",
                         str(args.dynamics), "--seed", str(args.seed)]):
                    raise SystemExit("dsafe fit-dynamics failed")
                self.walls["fit-dynamics"] = time.perf_counter() - t0
        self.dynamics = BicycleModel.load(args.dynamics) if args.dynamics else BicycleModel.default()

    def _cli(self, argv: list[str]) -> None:
        from dsafe_agents.cli import main

        if self.args.no_progress:
            argv = [*argv, "--no-progress"]
        rc = main(argv)
        if rc:
            raise SystemExit(f"`dsafe {' '.join(argv)}` failed with exit code {rc}")

    def encoder(self) -> Path:
        path = self.out / "encoder" / "encoder.pt"
        if not path.is_file():
            t0 = time.perf_counter()
            self._cli(["train", "encoder", "--data", str(self.args.eval_data), str(self.args.copilot_data),
                       "--out", str(path.parent), "--steps", str(self.b.encoder_steps),
                       "--batch-size", str(min(32, self.b.batch_size)), "--max-images", str(self.b.encoder_images),
                       "--val-every", "0", "--seed", str(self.args.seed)])
            self.walls["train/encoder"] = time.perf_counter() - t0
        return path

    def train(self, role: str, backbone: str, name: str, flags: list[str], obs: int, pred: int) -> Path:
        """Train one variant by ``dsafe train`` (skipped if its checkpoint exists); return the checkpoint."""
        folder = self.out / role / f"{backbone}_{name}"
        ckpt = folder / f"{role}.pt"
        if ckpt.is_file():
            return ckpt
        data = self.args.eval_data if role == "evaluator" else self.args.copilot_data
        argv = ["train", role, "--model", backbone, "--data", str(data), "--out", str(folder),
                "--t-obs", str(obs), "--t-pred", str(pred), "--steps", str(self.b.steps),
                "--batch-size", str(self.b.batch_size), "--lr", str(self.b.lr),
                "--val-fraction", str(self.b.val_fraction), "--val-every", "0", "--seed", str(self.args.seed),
                "--latent-cache", str(self.cache), "--channels", *map(str, self.b.channels), *flags]
        if "--no-vision" not in flags:
            argv += ["--encoder", str(self.encoder())]
        print(f"\n=== dsafe {' '.join(argv)}", flush=True)
        t0 = time.perf_counter()
        self._cli(argv)
        self.walls[f"train/{role}/{backbone}_{name}"] = time.perf_counter() - t0
        return ckpt

    def measure(self, role: str, key: str, ckpt: Path, guided: bool = False) -> dict[str, Any]:
        """Component metrics of one checkpoint (cached as ``records/<role>_<key>.json``)."""
        import torch

        from dsafe_agents.data.store import open_store
        from dsafe_agents.evaluation.component_metrics import copilot_trials, evaluator_metrics
        from dsafe_agents.policies import load_policy

        rec_path = self.out / "records" / f"{role}_{key}.json"
        if rec_path.is_file():
            return json.loads(rec_path.read_text())
        model = load_policy(ckpt, role)
        root = open_store(self.args.eval_data)
        progress = not self.args.no_progress
        t0 = time.perf_counter()
        torch.manual_seed(self.args.seed)
        if role == "evaluator":
            m = evaluator_metrics(model, self.args.eval_data, root, windows=self.b.eval_windows,
                                  samples=self.b.samples, episodes="val", seed=self.args.seed,
                                  latent_cache=self.cache, dynamics=self.dynamics, progress=progress)
        else:
            m = copilot_trials(model, self.args.eval_data, root, tracks=self.b.tracks, trials=self.b.trials,
                               guided=guided, seed=self.args.seed, latent_cache=self.cache,
                               dynamics=self.dynamics, progress=progress)
        wall = time.perf_counter() - t0
        self.walls[f"eval/{role}/{key}"] = wall
        rec = {"role": role, "key": key, "checkpoint": str(ckpt), "backbone": getattr(model, "KIND", "diffusion"),
               "config": model.config.to_dict(), "train_wall_s": model.train_info.get("wall_s"),
               "train_windows": model.train_info.get("train_windows"), "eval_wall_s": wall, **m}
        _write_json(rec, rec_path)
        keys = ("minADE_K", "minAOE_K", "f1", "collision_rate", "off_road_rate", "sample_time_s")
        print(f"--- {role} {key}: " + ", ".join(f"{k} {rec[k]:.4f}" for k in keys if k in rec), flush=True)
        return rec


def _pm(m: float, s: float | None = None, nd: int = 2) -> str:
    if m != m:  # NaN
        return "n/a"
    return f"{m:.{nd}f}" if s is None else f"{m:.{nd}f} ± {s:.{nd}f}"


def _ms(x: float) -> str:
    return f"{x:.3f}"


def _evaluator_row(label: str, horizon: str | None, r: dict) -> str:
    cells = [label] + ([horizon] if horizon else []) + [
        _pm(r["minADE_K"], r["minADE_K_std"]), _pm(r["minAOE_K"], r["minAOE_K_std"]),
        f"{_ms(r['sample_time_s'])} ± {_ms(r['sample_time_s_std'])}"]
    return "| " + " | ".join(cells) + " |"


def _copilot_row(label: str, horizon: str | None, r: dict) -> str:
    cells = [label] + ([horizon] if horizon else []) + [
        _pm(r["f1"]), _pm(r["collision_rate"], r["collision_rate_std"]),
        _pm(r["off_road_rate"], r["off_road_rate_std"]),
        f"{_ms(r['sample_time_s'])} ± {_ms(r['sample_time_s_std'])}",
        f"{r['tp']}/{r['fp']}/{r['fn']}/{r['tn']}"]
    return "| " + " | ".join(cells) + " |"


EV_HEAD = "minADE-K ↓ | minAOE-K (rad) ↓ | Comput. (s) ↓ |"
CO_HEAD = "F1 ↑ | Collision ↓ | Off-Rd. ↓ | Comput. (s) ↓ | TP/FP/FN/TN |"


def tables_markdown(recs: dict[str, dict], budget: AblationBudget, guided: bool) -> str:
    """The four Markdown tables from the records (keys ``<role>_<backbone>_<name>[_guided]``)."""
    g = "_guided" if guided else ""
    out = []
    if any(k.startswith("evaluator_diffusion") for k in recs):
        out += ["**Table I: evaluator ablations** (diffusion; minADE/minAOE over K = "
                f"{budget.samples} samples, mean ± std over held-out tracks)", "",
                "| Evaluator | Horizon Obs/Pred | " + EV_HEAD, "|---|---|---|---|---|"]
        for name, label, _, o, p in EVALUATOR_VARIANTS:
            r = recs.get(f"evaluator_diffusion_{name}")
            if r:
                out.append(_evaluator_row(label, f"{o}/{p}", r))
        out.append("")
    if any(k.startswith("copilot_diffusion") for k in recs):
        kind = "safety-guided plans (ρ = 1)" if guided else "unguided plans"
        out += [f"**Table II: copilot ablations** (diffusion, {kind}; {budget.tracks} tracks × {budget.trials} "
                "trials; rates mean ± std over tracks)", "",
                "| Copilot | Horizon Obs/Pred | " + CO_HEAD, "|---|---|---|---|---|---|---|"]
        for name, label, _, o, p in COPILOT_VARIANTS:
            r = recs.get(f"copilot_diffusion_{name}{g}")
            if r:
                out.append(_copilot_row(label, f"{o}/{p}", r))
        out.append("")
    if any(k.startswith("evaluator_") and "diffusion" not in k for k in recs):
        out += ["**Table IV: evaluator, diffusion against the baselines** (20/30)", "",
                "| Evaluator | " + EV_HEAD, "|---|---|---|---|"]
        rows = [("diffusion_default", "Ours")] + [(f"{b}_default", lab) for b, lab in BASELINE_ROWS]
        for key, label in rows:
            r = recs.get(f"evaluator_{key}")
            if r:
                out.append(_evaluator_row(label, None, r))
        out.append("")
    if any(k.startswith("copilot_") and "diffusion" not in k for k in recs):
        out += ["**Table V: copilot, diffusion against the baselines** (10/15; baselines sample plainly, they have "
                "no guidance)", "", "| Copilot | " + CO_HEAD, "|---|---|---|---|---|---|"]
        rows = ([("diffusion_default_guided", "Ours (guided)")] if guided else []) + \
            [("diffusion_default", "Ours (unguided)")] + [(f"{b}_default", lab) for b, lab in BASELINE_ROWS]
        for key, label in rows:
            r = recs.get(f"copilot_{key}")
            if r:
                out.append(_copilot_row(label, None, r))
        out.append("")
    return "\n".join(out)


def run(args: argparse.Namespace) -> int:
    import platform

    import torch

    torch.set_num_threads(1)
    for p in (args.eval_data, args.copilot_data):
        if not p.exists():
            raise SystemExit(f"store not found: {p}")
    budget = _budget(args)
    guided = not args.no_guided
    config = {"command": "dsafe ablate " + " ".join(_argv_of(args)), "budget_name": args.budget,
              "budget": asdict(budget), "tables": args.tables, "guided": guided, "seed": args.seed,
              "eval_data": str(args.eval_data), "copilot_data": str(args.copilot_data),
              "dynamics": "fitted by dsafe fit-dynamics on both stores" if args.fit_dynamics else
              (str(args.dynamics) if args.dynamics else "BicycleModel.default()"),
              "torch_threads": 1, "torch": torch.__version__, "machine": platform.processor() or platform.machine()}
    print("ablation config:", json.dumps(config, indent=2), flush=True)
    args.out.mkdir(parents=True, exist_ok=True)
    r = _Runner(args, budget)
    t_start = time.perf_counter()
    recs: dict[str, dict] = {}
    want = set(args.tables)
    jobs: list[tuple[str, str, str, list[str], int, int, bool]] = []
    if "1" in want or "4" in want:
        ev = EVALUATOR_VARIANTS if "1" in want else EVALUATOR_VARIANTS[:1]
        jobs += [("evaluator", "diffusion", n, f, o, p, False) for n, _, f, o, p in ev]
    if "4" in want:
        jobs += [("evaluator", b, "default", [], 20, 30, False) for b, _ in BASELINE_ROWS]
    if "2" in want or "5" in want:
        co = COPILOT_VARIANTS if "2" in want else COPILOT_VARIANTS[:1]
        jobs += [("copilot", "diffusion", n, f, o, p, guided) for n, _, f, o, p in co]
    if "5" in want:
        jobs += [("copilot", b, "default", [], 10, 15, False) for b, _ in BASELINE_ROWS]
    for role, backbone, name, flags, o, p, gd in jobs:
        ckpt = r.train(role, backbone, name, flags, o, p)
        key = f"{backbone}_{name}"
        if gd:
            recs[f"{role}_{key}_guided"] = r.measure(role, f"{key}_guided", ckpt, guided=True)
        if not gd or name == "default":
            recs[f"{role}_{key}"] = r.measure(role, key, ckpt)
        (args.out / "tables.md").write_text(tables_markdown(recs, budget, guided))  # partial tables as they come
    wall = time.perf_counter() - t_start
    md = tables_markdown(recs, budget, guided)
    (args.out / "tables.md").write_text(md)
    prev = json.loads((args.out / "ablate.json").read_text()) if (args.out / "ablate.json").is_file() else {}
    walls = {**prev.get("stage_wall_s", {}), **r.walls}
    _write_json({"config": config, "wall_s_this_invocation": wall, "stage_wall_s": walls,
                 "stage_wall_s_total": sum(walls.values())}, args.out / "ablate.json")
    print("\n" + md)
    print(f"wall time of this invocation {wall:.0f} s (all stages ever run in {args.out}: {sum(walls.values()):.0f} s)")
    print(f"wrote {args.out / 'tables.md'}, {args.out / 'ablate.json'}, {args.out / 'records'}/")
    return 0


def _argv_of(args: argparse.Namespace) -> list[str]:
    out = ["--out", str(args.out), "--budget", args.budget]
    for k in OVERRIDES:
        if getattr(args, k) is not None:
            out += [f"--{k.replace('_', '-')}", str(getattr(args, k))]
    out += ["--eval-data", str(args.eval_data), "--copilot-data", str(args.copilot_data), "--tables", *args.tables,
            "--seed", str(args.seed)]
    if args.fit_dynamics:
        out.append("--fit-dynamics")
    elif args.dynamics:
        out += ["--dynamics", str(args.dynamics)]
    return out + (["--no-guided"] if args.no_guided else [])
