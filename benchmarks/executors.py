"""Episodes per minute on each executor backend, with 1 and 2 workers, for one realistic episode.

    .venv/bin/python benchmarks/executors.py                          # 12 episodes of 200 steps, every backend
    .venv/bin/python benchmarks/executors.py --episodes 6 --backends local processes --workers 1 2
    .venv/bin/python benchmarks/executors.py --backends ray --address auto --workers 4 8   # on a running cluster

An episode is ``--max-steps`` steps of DSafeCarRacing-v0 driven by the ``expert`` driver from its own seed,
in a new env, as the benchmark's episodes are. *wall s* runs from the call to the last result and so
includes starting the workers (spawning processes, starting Ray and its actors); *first s* is the time
to the first result, most of it that start-up; *ep/min* is episodes over *wall s*; *ep/min warm* is
the episodes after the first ``workers`` results over the time after them (the rate once every
worker runs). The local backend runs one job at a time, so it is measured with 1 worker only. The
last column says whether the backend's results equal the first backend's, bit for bit.
"""

from __future__ import annotations

import argparse
import os
import time
from typing import Any

os.environ.setdefault("SDL_VIDEODRIVER", "dummy")

SECONDS_PER_MINUTE = 60.0


def expert_episode(job: dict[str, int], shared: Any) -> dict[str, Any]:
    """One episode of the expert from ``job["seed"]``, ``job["steps"]`` steps at most: its summary."""
    import gymnasium as gym

    import dsafe_env  # noqa: F401
    from dsafe_agents.data.rollout import run_episode
    from dsafe_agents.drivers import make_driver

    env = gym.make("DSafeCarRacing-v0")
    ep = run_episode(env, make_driver("expert"), job["seed"], max_steps=job["steps"])
    env.close()
    return {"steps": ep.steps, "progress": ep.progress, "min_sdf": ep.min_sdf, "collision_steps": ep.collision_steps}


def measure(backend: str, workers: int, jobs: dict[int, dict[str, int]], address: str | None) -> dict[str, Any]:
    """Run ``jobs`` on ``backend``: the results, and the seconds from the call to each of them."""
    from dsafe_agents.executors import make_executor, run_jobs

    options: dict[str, Any] = {"workers": workers} if address is None else {"workers": workers, "address": address}
    start = time.perf_counter()
    times, results = [], {}
    for key, result in run_jobs(expert_episode, jobs, executor=make_executor(backend, **options), retries=0,
                                progress=False):
        times.append(time.perf_counter() - start)
        results[key] = result
    return {"times": times, "results": results}


def main(argv: list[str] | None = None) -> int:
    from dsafe_agents.executors import EXECUTORS

    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--episodes", type=int, default=12, help="episodes per backend and worker count")
    p.add_argument("--max-steps", type=int, default=200, help="steps per episode")
    p.add_argument("--seed", type=int, default=0, help="first track seed")
    p.add_argument("--backends", nargs="+", default=list(EXECUTORS), choices=list(EXECUTORS))
    p.add_argument("--workers", nargs="+", type=int, default=[1, 2])
    p.add_argument("--address", default=None, help="the ray backend's address (default: a local instance); "
                   "give it with --backends ray")
    args = p.parse_args(argv)
    for name in ("episodes", "max_steps"):
        if getattr(args, name) < 1:
            p.error(f"--{name.replace('_', '-')} must be >= 1, got {getattr(args, name)}")
    if any(w < 1 for w in args.workers):
        p.error(f"--workers must all be >= 1, got {args.workers}")
    jobs = {i: {"seed": args.seed + i, "steps": args.max_steps} for i in range(args.episodes)}
    print(f"{args.episodes} episodes of {args.max_steps} steps (expert, DSafeCarRacing-v0), {os.cpu_count()} CPUs")
    print(f"{'backend':<10} {'workers':>7} {'wall s':>7} {'first s':>7} {'ep/min':>7} {'ep/min warm':>11} "
          f"{'same':>5}", flush=True)
    reference = None
    for backend in args.backends:
        most = EXECUTORS[backend].max_workers
        for workers in [w for w in args.workers if most is None or w <= most]:
            m = measure(backend, workers, jobs, args.address)
            reference = m["results"] if reference is None else reference
            same = sorted(m["results"].items()) == sorted(reference.items())
            times = m["times"]
            rate = args.episodes / times[-1] * SECONDS_PER_MINUTE
            warm = (f"{(args.episodes - workers) / (times[-1] - times[workers - 1]) * SECONDS_PER_MINUTE:.1f}"
                    if args.episodes > workers else "–")
            print(f"{backend:<10} {workers:>7} {times[-1]:>7.1f} {times[0]:>7.1f} {rate:>7.1f} {warm:>11} "
                  f"{str(same):>5}", flush=True)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
