"""Copy a demonstration store into Zarr v2 (for zarr 2 and diffusion_policy's ReplayBuffer) or Zarr v3.

Examples::

    dsafe convert --zarr-format 2 data/copilot.zarr data/copilot_v2.zarr
    dsafe convert --zarr-format 3 data/copilot_v2.zarr data/copilot_v3.zarr

Every episode of IN is checked against its checksums while it is copied, and
OUT is read back and checked before it appears (it is built beside OUT and
renamed into place). OUT must not exist. The copy keeps the rows, dtypes,
chunking and attributes; a store of format version 1 (no checksums) is
upgraded to the current version. See docs/datasets.md.
"""

from __future__ import annotations

import argparse
from pathlib import Path

from dsafe_agents.commands._common import usage_error


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("src", type=Path, metavar="IN", help="the .zarr store to copy")
    parser.add_argument("dst", type=Path, metavar="OUT", help="the new .zarr store (must not exist)")
    parser.add_argument("--zarr-format", type=int, choices=(2, 3), required=True,
                        help="Zarr format of OUT: 2 (zarr 2, diffusion_policy) or 3")


def run(args: argparse.Namespace) -> int:
    import sys
    import time

    from dsafe_agents.data.convert import convert_store

    t0 = time.perf_counter()
    try:
        s = convert_store(args.src, args.dst, zarr_format=args.zarr_format)
    except (ValueError, FileNotFoundError) as e:  # not a store, a damaged one, OUT taken
        return usage_error("convert", e).code
    except OSError as e:  # the disk refused a write
        print(f"dsafe convert: error: {e}", file=sys.stderr)
        return 1
    print(f"{args.dst}: {s['episodes']} episodes, {s['rows']} rows, Zarr v{s['from_format']} -> v{s['to_format']} "
          f"(format version {s['from_version']} -> {s['to_version']}), every episode checked; "
          f"{time.perf_counter() - t0:.1f} s")
    return 0
