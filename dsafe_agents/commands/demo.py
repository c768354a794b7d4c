"""The main job, headless: the handover benchmark with the shipped models, plus a picture of the track and SDF.

1. Drives one episode with a centreline-following controller and writes
   ``OUT/demo_track.png``: the safety certificate V (signed distance, world
   units) with the driven path, and the top-down render.
2. With the shipped default models and configuration (``dsafe_agents/defaults``), drives
   every driver on a fixed set of unseen track seeds alone and assisted and prints the primary
   table (failures prevented and introduced, false takeovers, the copilot's share, lead time,
   progress), then the Table III-style handover comparison, the rho sweeps, the command traces
   and a handover GIF, all into ``OUT/handover`` (``--env-only`` skips it);
3. runs it again handing over ``--forced-lead`` seconds before each unassisted
   failure (the handovers under imminent danger) into ``OUT/handover_forced``.
"""

from __future__ import annotations

import argparse
from pathlib import Path

from dsafe_agents.commands._common import add_config_arguments, resolve_config, usage_error


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--out", type=Path, default=Path("outputs"), help="output folder")
    parser.add_argument("--seed", type=int, default=0, help="track / episode seed of the track picture")
    parser.add_argument("--max-steps", type=int, default=1000, help="step limit of the track picture's episode")
    parser.add_argument("--env-only", action="store_true", help="only the track picture, no benchmark")
    parser.add_argument("--episodes", type=int, default=3, help="benchmark track seeds per driver and human preset")
    parser.add_argument("--drive-steps", type=int, default=400, help="steps of a drive of the primary table")
    parser.add_argument("--humans", default="distracted,aggressive,novice", help="Table III's human presets")
    parser.add_argument("--workers", type=int, default=2, help="benchmark worker processes")
    parser.add_argument("--bench-steps", type=int, default=500, help="step limit of a benchmark episode")
    parser.add_argument("--forced-lead", type=float, default=0.4,
                        help="seconds before the unassisted failure of the forced-handover table (0: skip it)")
    add_config_arguments(parser)


def run(args: argparse.Namespace) -> int:
    track_picture(args)
    if args.env_only:
        return 0
    assist = resolve_config(args, "demo")
    try:
        models = assist.models.load()
    except FileNotFoundError as e:
        print(f"skipping the handover benchmark: {e}")
        return 0
    humans = tuple(h for h in args.humans.split(",") if h)
    drives(args.out / "handover", models, assist, args)
    handover(args.out / "handover", models, assist, humans, args, forced_lead=None)
    if args.forced_lead:
        handover(args.out / "handover_forced", models, assist, humans, args, forced_lead=args.forced_lead)
    return 0


def drives(out: Path, models, assist, args: argparse.Namespace) -> None:
    """The primary table: every driver's drives assisted against the same driver alone."""
    import time

    from dsafe_agents.evaluation.drives import DrivesConfig, run_drives, write_drives_report
    from dsafe_agents.evaluation.sweeps import SweepOptions

    try:
        cfg = DrivesConfig(episodes=args.episodes, max_steps=args.drive_steps, workers=args.workers, assist=assist)
    except ValueError as e:
        raise usage_error("demo", e) from e
    t0 = time.perf_counter()
    records = run_drives(cfg, models, SweepOptions.for_workers(args.workers))
    table = write_drives_report(out, records, cfg, time.perf_counter() - t0)
    print(f"\nShared autonomy on whole drives, each against the same driver alone:\n{table}")


def handover(out: Path, models, assist, humans, args: argparse.Namespace, *, forced_lead: float | None) -> None:
    """The handover benchmark on the demo's seeds; figures only for the triggered run."""
    import time

    from dsafe_agents.controller import HANDOVER_METHODS
    from dsafe_agents.evaluation.benchmark import BenchmarkConfig, run_benchmark
    from dsafe_agents.evaluation.report import FigureOptions, write_figures, write_report

    try:
        cfg = BenchmarkConfig(episodes=args.episodes, humans=humans, methods=HANDOVER_METHODS,
                              max_steps=args.bench_steps, workers=args.workers, assist=assist,
                              forced_lead=forced_lead)
    except ValueError as e:
        raise usage_error("demo", e) from e
    t0 = time.perf_counter()
    result = run_benchmark(cfg, models)
    wall = time.perf_counter() - t0
    tables = write_report(out, result, cfg, wall)
    title = "handed over {forced_lead} s before the unassisted failure" if forced_lead else "with the shipped trigger"
    print(f"\nTable III, {title.format(forced_lead=forced_lead)}:\n{tables['table_iii']}")
    print(f"\nTrigger against the unassisted counterfactual:\n{tables['trigger']}")
    print(f"\nJerk and fidelity over the paper's window as written:\n{tables['paper_window']}")
    if forced_lead is None:
        opts = FigureOptions(sweep_triggers=8, rho_min_values=(0.1, 0.3, 0.6, 1.0), rho_min_episodes=1)
        for path in write_figures(out, cfg, models, result, opts):
            print(f"wrote {path}")
    print(f"wrote {out} in {wall / 60:.1f} min of episodes")


def track_picture(args: argparse.Namespace) -> None:
    """One centreline-following episode; the certificate with the path and the top-down render."""
    import gymnasium as gym
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    import numpy as np

    import dsafe_env  # noqa: F401  (registers the env)
    from dsafe_agents.drivers import CenterlineDriver

    if args.max_steps < 1:
        raise SystemExit(f"--max-steps must be >= 1, got {args.max_steps}")
    env = gym.make("DSafeCarRacing-v0", render_mode="rgb_array", max_episode_steps=args.max_steps)
    driver = CenterlineDriver()
    obs, info = env.reset(seed=args.seed)
    driver.reset(env, seed=args.seed)
    path = [obs["state"][:2].copy()]
    collisions = off_road = steps = 0
    total = 0.0
    done = False
    while not done:
        obs, reward, terminated, truncated, info = env.step(driver.act(obs, info))
        path.append(obs["state"][:2].copy())
        collisions += info["collision"]
        off_road += info["off_road"]
        total += reward
        steps += 1
        done = terminated or truncated
    path = np.asarray(path)
    u = env.unwrapped
    u.set_overlay("path", path, color=(255, 200, 0))
    frame = env.render()
    cert = u.certificate
    x0, x1, y0, y1 = cert.extent
    args.out.mkdir(parents=True, exist_ok=True)
    fig, axes = plt.subplots(1, 2, figsize=(14, 6))
    lim = 3 * u.track_half_width  # colour range: the road and its surroundings
    im = axes[0].imshow(cert.grid, origin="lower", extent=(x0, x1, y0, y1), cmap="RdBu", vmin=-lim, vmax=lim)
    axes[0].contour(cert.grid, levels=[0.0], colors="k", linewidths=0.5, origin="lower", extent=(x0, x1, y0, y1))
    for ob in u.obstacles:
        c = np.vstack([ob.corners(), ob.corners()[:1]])
        axes[0].plot(c[:, 0], c[:, 1], color="red", lw=1)
    axes[0].plot(path[:, 0], path[:, 1], color="orange", lw=1, label="driven path")
    axes[0].set_title("safety certificate V (world units), zero contour in black")
    axes[0].legend(loc="lower right")
    fig.colorbar(im, ax=axes[0], shrink=0.8)
    axes[1].imshow(frame)
    axes[1].set_title("top-down render")
    axes[1].axis("off")
    fig.suptitle(f"DSafeCarRacing-v0, seed {args.seed}: {steps} steps, progress {info['progress']:.0%}")
    fig.tight_layout()
    out = args.out / "demo_track.png"
    fig.savefig(out, dpi=90)
    plt.close(fig)
    env.close()
    print(
        f"seed {args.seed}: {steps} steps ({steps / 10:.1f} s simulated), return {total:.1f}, "
        f"progress {info['progress']:.1%}, lap complete {info['lap_complete']}, "
        f"collision steps {collisions}, off-road steps {off_road}"
    )
    print(f"wrote {out}")
