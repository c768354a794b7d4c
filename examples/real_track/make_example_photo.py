"""Regenerate ``track.jpg`` and ``markers.json``: the synthetic photograph (seed 0) and its four fiducials.

``markers.json`` holds what a lab would measure: the fiducials' world
positions (motion capture) and their pixel positions in the photo, rounded
to half a pixel as if clicked by hand. Usage: ``python make_example_photo.py``
"""

from __future__ import annotations

import json
from pathlib import Path

import imageio.v3 as iio
import numpy as np

from dsafe_env.real.synthetic import synthetic_track_photo

HERE = Path(__file__).parent
SEED = 0


def main() -> None:
    photo = synthetic_track_photo(seed=SEED)
    iio.imwrite(HERE / "track.jpg", photo.image, quality=90)
    markers = {
        "synthetic_seed": SEED,
        "world": photo.marker_world.round(3).tolist(),
        "pixel": (np.round(photo.marker_pixel * 2) / 2).tolist(),
    }
    (HERE / "markers.json").write_text(json.dumps(markers, indent=2) + "\n")
    print(f"wrote {HERE / 'track.jpg'} ({photo.image.shape[1]}x{photo.image.shape[0]}) and markers.json")


if __name__ == "__main__":
    main()
