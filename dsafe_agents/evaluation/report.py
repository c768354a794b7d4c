"""Writing a handover benchmark's results: records, tables, the resolved config and the figures.

``write_report`` writes ``records.json`` / ``records.csv`` (one row per episode), ``table_iii.md``,
``trigger.md``, ``paper_window.md`` (jerk and fidelity over the paper's window as written) and
``config.json`` (the resolved benchmark configuration). ``write_figures`` adds ``rho_sweep.png``,
``unsafe_vs_rho.png``, ``rho_min_tradeoff.png``, ``command_traces.png`` and ``handover.gif``.
"""

from __future__ import annotations

import csv
import dataclasses
import json
import platform
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from dsafe_agents.evaluation.benchmark import (
    BenchmarkConfig,
    assisted_episode,
    paper_window_table,
    run_benchmark,
    table_iii,
    trigger_table,
)
from dsafe_agents.evaluation.sweeps import SweepOptions
from dsafe_agents.policy import own_chain

TRACED_METHODS = ("diffusion_safe", "hard_switch", "simple_blend")  # the methods of the command-trace figure


def _atomic_text(path: Path, text: str) -> None:
    tmp = path.with_name(f".{path.name}.tmp")
    tmp.write_text(text)
    tmp.replace(path)


def write_report(out: Path, result: dict[str, Any], config: BenchmarkConfig, wall_s: float) -> dict[str, str]:
    """Write the records, the three tables and the resolved config into ``out``; returns the tables."""
    out.mkdir(parents=True, exist_ok=True)
    records = result["records"]
    _atomic_text(out / "records.json", json.dumps(records, indent=1, default=float))
    keys = sorted({k for r in records for k in r})
    tmp = out / ".records.csv.tmp"
    with open(tmp, "w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=keys)
        w.writeheader()
        w.writerows(records)
    tmp.replace(out / "records.csv")
    machine = f"{platform.machine()}, {config.workers} worker process(es) with 1 torch thread each"
    forced = f" --forced-lead {config.forced_lead}" if config.forced_lead is not None else ""
    humans = ",".join(f"human:{h}" for h in config.humans)
    header = (f"`dsafe benchmark --episodes {config.episodes} --handover-drivers {humans} --methods "
              f"{','.join(config.methods)}{forced}` — seeds {config.seed}..{config.seed + config.episodes - 1}, "
              f"{machine}, {wall_s / 60:.1f} min\n\n")
    tables = {"table_iii": table_iii(records, config.methods), "trigger": trigger_table(records, config.methods),
              "paper_window": paper_window_table(records, config.methods)}
    for name, text in tables.items():
        _atomic_text(out / f"{name}.md", header + text + "\n")
    _atomic_text(out / "config.json", json.dumps(config.to_dict(), indent=1, default=str) + "\n")
    return tables


@dataclass(frozen=True)
class FigureOptions:
    """What :func:`write_figures` draws.

    Attributes:
        sweep_triggers: trigger situations replanned in the ρ sweeps.
        rho_min_values: ρ_min values of the trade-off figure (empty: skip it).
        rho_min_episodes: track seeds per human for each ρ_min value.
        sweep_samples: plans per situation and ρ in the sweeps.
    """

    sweep_triggers: int = 12
    rho_min_values: tuple[float, ...] = (0.1, 0.3, 0.5, 0.7, 1.0)
    rho_min_episodes: int = 4
    sweep_samples: int = 8


def write_figures(out: Path, config: BenchmarkConfig, models: tuple[Any, Any, Any], result: dict[str, Any],
                  options: FigureOptions | None = None) -> list[Path]:
    """The ρ sweeps, the ρ_min trade-off, the command traces and the GIF of one handover."""
    from dsafe_agents.evaluation import plots

    opts = options or FigureOptions()
    records, contexts = result["records"], result["contexts"]
    written: list[Path] = []
    ctx = [c for c in contexts if c["method"] == "diffusion_safe"][: opts.sweep_triggers]
    if ctx:
        rhos = np.linspace(0.0, 1.0, 6)
        sweep = plots.rho_sweep(ctx, models, rhos, config.assist, samples=opts.sweep_samples,
                                sampler=own_chain(models[1]) or config.assist.sampler.build(),
                                env_kwargs=config.env_kwargs)
        written += plots.plot_rho_sweep(rhos, sweep, out)
    triggered = [r for r in records if r["method"] == "diffusion_safe" and r["triggered"]]
    if opts.rho_min_values and triggered:
        rows = []
        sub = dataclasses.replace(config, episodes=max(1, min(config.episodes, opts.rho_min_episodes)),
                                  methods=("diffusion_safe",))
        for v in opts.rho_min_values:
            assist = config.assist.override({"authority.rho_min": v})
            recs = run_benchmark(dataclasses.replace(sub, assist=assist), models,
                                 SweepOptions.for_workers(config.workers, progress=False))["records"]
            trig = [r for r in recs if r["triggered"]]
            if trig:
                rows.append({"rho_min": v, "jerk": float(np.mean([r["jerk"] for r in trig])),
                             "unsafe": float(np.mean([not r["success"] for r in trig])), "n": len(trig)})
        if rows:
            written.append(plots.plot_rho_min(rows, out))
    written += _command_traces(out, config, models, records)
    return written


def _command_traces(out: Path, config: BenchmarkConfig, models: tuple[Any, Any, Any],
                    records: list[dict[str, Any]]) -> list[Path]:
    """Fig. 10's command traces (steering, longitudinal, ρ) of one handover that each of ``TRACED_METHODS`` triggered
    on, and diffusion_safe's GIF of it."""
    from dsafe_agents.evaluation import plots

    def triggered(method: str) -> set:
        return {(r["human"], r["seed"]) for r in records if r["method"] == method and r["triggered"]}

    pairs = set.intersection(*(triggered(m) for m in TRACED_METHODS))
    if not pairs:
        return []
    human, seed = sorted(pairs)[0]
    traces, written = {}, []
    for m in TRACED_METHODS:
        res = assisted_episode(m, human, seed, models, config, render=(m == "diffusion_safe"))
        rec = res["record"]
        traces[m] = {"executed": res["trace"]["executed"], "human": res["trace"]["human"],
                     "rho": res["trace"]["rho"], "window": (rec["trigger_step"], rec["window_end"])}
        if m == "diffusion_safe":
            s, e = rec["trigger_step"], rec["window_end"]
            written.append(plots.write_gif(res["frames"][max(0, s - 20): e + 25], out / "handover.gif"))
    written.append(plots.plot_command_traces(traces, out, f"human:{human}, seed {seed}"))
    return written
