"""Rotated patch crops per second (paper Sec. III-B: one crop per 100 Hz motion-capture pose).

Crops a random walk of poses over the synthetic track photograph and prints
crops/s and the share of the 10 ms budget of a 100 Hz pose stream, for both
interpolations. Usage: ``python benchmarks/patch_cropper.py [--crops 3000] [--seed 0]``
"""

from __future__ import annotations

import argparse
import platform
import time

import numpy as np

from dsafe_env.real.patch_cropper import PatchCropper
from dsafe_env.real.synthetic import SyntheticTrackConfig, synthetic_track_photo


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--crops", type=int, default=3000)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--pixels-per-unit", type=float, default=4.0)
    args = ap.parse_args()
    photo = synthetic_track_photo(SyntheticTrackConfig(pixels_per_unit=args.pixels_per_unit), seed=args.seed)
    rng = np.random.default_rng(args.seed)
    c = photo.centerline
    idx = rng.integers(len(c), size=args.crops)
    poses = np.column_stack([c[idx] + rng.normal(0, 2.0, (args.crops, 2)), rng.uniform(-np.pi, np.pi, args.crops)])
    h, w = photo.image.shape[:2]
    print(f"photo {w}x{h} px, patch 60x60 px -> 96x96, {args.crops} crops, numpy {np.__version__}, "
          f"{platform.processor() or platform.machine()}, python {platform.python_version()}")
    for interpolation in ("bilinear", "nearest"):
        crop = PatchCropper(photo.image, photo.homography, patch_size=60, output_size=96, interpolation=interpolation)
        for p in poses[:50]:  # warm-up
            crop.crop(p)
        start = time.perf_counter()
        for p in poses:
            crop.crop(p)
        dt = (time.perf_counter() - start) / args.crops
        print(f"{interpolation:>8}: {1 / dt:8.0f} crops/s, {dt * 1e3:.3f} ms per crop = "
              f"{dt / 0.01 * 100:.1f}% of a 100 Hz period")


if __name__ == "__main__":
    main()
