"""Build a track map (safety certificate, centreline, obstacles) from a top-down photo of a taped track.

Writes ``OUT`` (an ``.npz`` for ``gym.make("DSafeMapTrack-v0", track_map=OUT)``)
and, with ``--markers``, the fitted homography next to it (``OUT`` with
``.homography.json``). Markers are a JSON file ``{"world": [[x, y], ...],
"pixel": [[u, v], ...]}`` with four or more pairs (paper Sec. III-B).
"""

from __future__ import annotations

import argparse
from pathlib import Path

from dsafe_agents.commands._common import usage_error


def _rgb(text: str) -> tuple[int, int, int]:
    parts = text.split(",")
    if len(parts) != 3:
        raise argparse.ArgumentTypeError(f"expected R,G,B, got {text!r}")
    try:
        return tuple(int(p) for p in parts)  # type: ignore[return-value]
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected three integers R,G,B, got {text!r}") from None


def add_arguments(parser: argparse.ArgumentParser) -> None:
    import inspect

    from dsafe_env.real.track_map import SegmentationConfig as Seg
    from dsafe_env.real.track_map import TrackMap

    def rgb(c: tuple[float, ...]) -> str:
        return ",".join(f"{x:g}" for x in c)

    parser.add_argument("image", type=Path, help="the top-down photograph (RGB)")
    where = parser.add_mutually_exclusive_group(required=True)
    where.add_argument("--markers", type=Path, help="JSON of world/pixel point pairs for the homography")
    where.add_argument("--scale", type=float, help="world units per pixel of an orthographic, north-up photo")
    parser.add_argument("--resolution", type=float, default=0.5, help="world units per map cell")
    parser.add_argument("--out", type=Path, default=Path("outputs/map.npz"), help="output .npz")
    parser.add_argument("--tape-color", type=_rgb, default=None,
                        help=f"R,G,B of the tape (default: {rgb(Seg.tape_color)})")
    parser.add_argument("--tape-tolerance", type=float, default=None,
                        help=f"RGB distance counted as tape (default: {Seg.tape_tolerance:g})")
    parser.add_argument("--obstacle-color", type=_rgb, default=None,
                        help=f"R,G,B of the obstacle blocks (default: {rgb(Seg.obstacle_color)})")
    parser.add_argument("--obstacle-tolerance", type=float, default=None,
                        help=f"RGB distance counted as obstacle (default: {Seg.obstacle_tolerance:g})")
    parser.add_argument("--direction", choices=["ccw", "cw"],
                        default=inspect.signature(TrackMap.from_image).parameters["direction"].default,
                        help="driving direction")


def run(args: argparse.Namespace) -> int:
    import json

    import numpy as np

    from dsafe_env.real import Homography, SegmentationConfig, TrackMap

    overrides = {k: v for k, v in (("tape_color", args.tape_color), ("tape_tolerance", args.tape_tolerance),
                                   ("obstacle_color", args.obstacle_color),
                                   ("obstacle_tolerance", args.obstacle_tolerance)) if v is not None}
    try:
        seg = SegmentationConfig(**overrides)
        if args.markers is not None:
            if not args.markers.is_file():
                raise ValueError(f"markers file {str(args.markers)!r} does not exist")
            m = json.loads(args.markers.read_text())
            if "world" not in m or "pixel" not in m:
                raise ValueError(f"{args.markers} must hold 'world' and 'pixel' point lists")
            hom = Homography.from_correspondences(np.array(m["world"], dtype=float), np.array(m["pixel"], dtype=float))
            print(f"homography from {len(m['world'])} pairs: reprojection rms {hom.rms_error:.3g} px")
        else:
            hom = args.scale
        track = TrackMap.from_image(args.image, hom, resolution=args.resolution, segmentation=seg,
                                    direction=args.direction)
    except ValueError as e:
        return usage_error("map-from-photo", e).code
    args.out.parent.mkdir(parents=True, exist_ok=True)
    track.save(args.out)
    if args.markers is not None:
        track.homography.save(args.out.with_suffix(".homography.json"))
    h, w = track.road_mask.shape
    print(f"map {w}x{h} cells of {track.resolution}: centreline {len(track.centerline)} points, "
          f"half width {track.half_width:.2f}, {len(track.obstacles)} obstacles -> {args.out}")
    return 0
