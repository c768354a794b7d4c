"""Throughput of the demonstration-data path: recording episodes into a store, and reading training windows.

    .venv/bin/python benchmarks/datasets.py --store data/eval.zarr     # windows over an existing store
    .venv/bin/python benchmarks/datasets.py --collect 5                # also time recording 5 expert episodes

Prints the config it ran with and windows/s for: state/action windows, lazy
image windows and in-memory image windows (random indices, seed 0).
"""

from __future__ import annotations

import argparse
import os
import tempfile
import time

import numpy as np


def main(argv: list[str] | None = None) -> int:
    from dsafe_agents.data.collect import collect
    from dsafe_agents.data.store import open_store
    from dsafe_agents.data.windows import WindowDataset

    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--store", default="data/eval.zarr")
    p.add_argument("--t-obs", type=int, default=2)
    p.add_argument("--t-pred", type=int, default=16)
    p.add_argument("--samples", type=int, default=300)
    p.add_argument("--collect", type=int, default=0, help="also record this many expert episodes into a temp store")
    args = p.parse_args(argv)
    if args.collect:
        with tempfile.TemporaryDirectory() as tmp:
            t0 = time.perf_counter()
            s = collect(os.path.join(tmp, "bench.zarr"), ["expert"], args.collect, progress=False)
            wall = time.perf_counter() - t0
        print(f"collect: {args.collect} expert episodes, {s['steps']} steps in {wall:.1f} s "
              f"({s['steps'] / wall:.0f} recorded steps/s, env + driver + compression)")
    root = open_store(args.store)
    n_rows = int(root["meta/episode_ends"][-1])
    print(f"store {args.store}: {root['meta/episode_ends'].shape[0]} episodes, {n_rows} rows; "
          f"t_obs={args.t_obs}, t_pred={args.t_pred}, {args.samples} random windows")
    rng = np.random.default_rng(0)
    for label, kw in (("state/action", {}), ("lazy images", {"include_images": True}),
                      ("in-memory images", {"include_images": True, "images_in_memory": True})):
        t0 = time.perf_counter()
        ds = WindowDataset(root, args.t_obs, args.t_pred, **kw)
        load = time.perf_counter() - t0
        idx = rng.integers(0, len(ds), args.samples)
        t0 = time.perf_counter()
        for i in idx:
            ds[int(i)]
        rate = args.samples / (time.perf_counter() - t0)
        print(f"{label:>17}: {rate:>8.0f} windows/s (dataset built in {load:.2f} s)")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
