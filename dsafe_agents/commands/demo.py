"""The main job, headless: the handover benchmark with the shipped models, plus a picture of the track and SDF.

1. Drives one episode (at most ``--picture-max-steps`` steps) with a centreline-following controller and
   writes ``OUT/demo_track.png``: the safety certificate V (signed distance, world
   units) with the driven path, and the top-down render.
2. With the shipped default models and configuration (``dsafe_agents/defaults``), drives
   every driver on a fixed set of unseen track seeds alone and assisted for ``--max-steps`` steps and
   prints the primary table (failures prevented and introduced, false takeovers, the copilot's share,
   lead time, progress), then the Table III-style handover comparison of ``--handover-drivers`` (episodes
   of at most ``--handover-max-steps`` steps), the rho sweeps, the command traces
   and a handover GIF, all into ``OUT/handover`` (``--env-only`` skips it);
3. runs it again handing over ``--forced-lead`` seconds before each unassisted
   failure (the handovers under imminent danger) into ``OUT/handover_forced``.
"""

from __future__ import annotations

import argparse
from pathlib import Path

from dsafe_agents.commands._common import (
    add_config_arguments,
    driver_list,
    human_presets,
    human_specs,
    resolve_config,
    usage_error,
)

ENV_ID = "DSafeCarRacing-v0"


EPISODES = 3  # benchmark track seeds per driver and human preset: the demo's few minutes
HANDOVER_MAX_STEPS = 500  # step limit of a demo handover episode
PICTURE_SEED = 0  # track / episode seed of the track picture
# the demo's figures: fewer situations and values than `dsafe benchmark`'s, for its few minutes
DEMO_FIGURES = {"sweep_triggers": 8, "rho_min_values": (0.1, 0.3, 0.6, 1.0), "rho_min_episodes": 1}


def add_arguments(parser: argparse.ArgumentParser) -> None:
    import gymnasium as gym

    import dsafe_env  # noqa: F401  (registers the env)
    from dsafe_agents.evaluation.benchmark import BenchmarkConfig as Handovers
    from dsafe_agents.evaluation.drives import DrivesConfig as Drives
    from dsafe_agents.evaluation.pipeline import FORCED_LEAD

    parser.add_argument("--out", type=Path, default=Path("outputs"), help="output folder")
    parser.add_argument("--seed", type=int, default=PICTURE_SEED, help="track / episode seed of the track picture")
    parser.add_argument("--picture-max-steps", type=int, default=gym.spec(ENV_ID).max_episode_steps,
                        help="step limit of the track picture's episode")
    parser.add_argument("--env-only", action="store_true", help="only the track picture, no benchmark")
    parser.add_argument("--episodes", type=int, default=EPISODES,
                        help="benchmark track seeds per driver and human preset")
    parser.add_argument("--max-steps", type=int, default=Drives.max_steps,
                        help="steps of a drive of the primary table (10 Hz)")
    parser.add_argument("--handover-drivers", type=driver_list, default=human_specs(Handovers.humans),
                        metavar="human:PRESET[,...]", help="comma-separated human presets of Table III")
    parser.add_argument("--handover-max-steps", type=int, default=HANDOVER_MAX_STEPS,
                        help="step limit of an episode of Table III (10 Hz)")
    parser.add_argument("--workers", type=int, default=Drives.workers, help="benchmark worker processes")
    parser.add_argument("--forced-lead", type=float, default=FORCED_LEAD,
                        help="seconds before the unassisted failure of the forced-handover table (0: skip it)")
    add_config_arguments(parser)


def run(args: argparse.Namespace) -> int:
    try:  # a bad flag is named before anything is written
        humans = human_presets(args.handover_drivers, "--handover-drivers")
    except ValueError as e:
        raise usage_error("demo", e) from e
    assist = resolve_config(args, "demo")
    track_picture(args)
    if args.env_only:
        return 0
    try:
        models = assist.models.load()
    except FileNotFoundError as e:
        print(f"skipping the handover benchmark: {e}")
        return 0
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
        cfg = DrivesConfig(episodes=args.episodes, max_steps=args.max_steps, workers=args.workers, assist=assist)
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
                              max_steps=args.handover_max_steps, workers=args.workers, assist=assist,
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
        opts = FigureOptions(**DEMO_FIGURES)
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

    if args.picture_max_steps < 1:
        raise usage_error("demo", f"--picture-max-steps must be >= 1, got {args.picture_max_steps}")
    env = gym.make(ENV_ID, render_mode="rgb_array", max_episode_steps=args.picture_max_steps)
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
    fig.suptitle(f"{ENV_ID}, seed {args.seed}: {steps} steps, progress {info['progress']:.0%}")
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
