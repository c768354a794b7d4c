"""From a top-down photo of a taped track to a safety certificate and a drivable environment (paper Sec. III, Fig. 3).

1. homography from the four fiducials (``markers.json``: world and pixel positions);
2. ``TrackMap.from_image``: tape and obstacle segmentation, world grid, SDF certificate;
3. for the bundled synthetic photo, the accuracy against its exact ground truth;
4. ``DSafeMapTrack-v0`` on the map, driven one lap by the centreline driver, and ego patches
   cropped from the photo along the way.

Usage: ``python examples/real_track/map_from_photo.py [--image track.jpg] [--markers markers.json] [--out DIR]``
"""

from __future__ import annotations

import argparse
import json
import os
from pathlib import Path

os.environ.setdefault("SDL_VIDEODRIVER", "dummy")

import gymnasium as gym  # noqa: E402
import imageio.v3 as iio  # noqa: E402
import numpy as np  # noqa: E402

import dsafe_env  # noqa: E402,F401
from dsafe_env.real import Homography, PatchCropper, TrackMap  # noqa: E402

HERE = Path(__file__).parent


def check_against_ground_truth(seed: int, hom: Homography, track: TrackMap) -> None:
    """IoU, SDF and homography errors against the synthetic photo's exact ground truth."""
    from dsafe_env.real.synthetic import synthetic_track_photo

    truth = synthetic_track_photo(seed=seed)
    pts = truth.centerline
    err_h = np.linalg.norm(hom.world_to_pixel(pts) - truth.homography.world_to_pixel(pts), axis=1)
    seg = track.segmentation
    a, b = seg.drivable, truth.drivable_px()
    h, w = track.road_mask.shape
    xs = track.origin[0] + track.resolution * np.arange(w)
    ys = track.origin[1] + track.resolution * np.arange(h)
    grid = np.stack(np.broadcast_arrays(xs[None, :], ys[:, None]), axis=-1)
    analytic = np.minimum(truth.road_sdf(grid), np.min([o.signed_distance(grid) for o in truth.obstacles], axis=0))
    inside = analytic > 0  # where min(road, obstacles) is the exact signed distance
    sdf_err = np.abs(track.certificate.grid - analytic)[inside]
    print(f"homography from 4 clicked markers: on the track {err_h.mean():.3f} px mean, {err_h.max():.3f} px max "
          f"from the true one")
    print(f"drivable-pixel IoU vs ground truth: {(a & b).sum() / (a | b).sum():.4f}")
    print(f"SDF vs analytic on the drivable surface: mean {sdf_err.mean():.3f}, max {sdf_err.max():.3f} world units "
          f"(cell {track.resolution})")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--image", type=Path, default=HERE / "track.jpg", help="the top-down photograph")
    ap.add_argument("--markers", type=Path, default=HERE / "markers.json",
                    help="JSON of the marker pixels and their world coordinates")
    ap.add_argument("--resolution", type=float, default=0.5, help="world units per map cell")
    ap.add_argument("--out", type=Path, default=Path("outputs/real_track"), help="output folder")
    args = ap.parse_args()
    args.out.mkdir(parents=True, exist_ok=True)

    markers = json.loads(args.markers.read_text())
    hom = Homography.from_correspondences(np.array(markers["world"]), np.array(markers["pixel"]))
    print(f"homography: {len(markers['world'])} markers, reprojection rms {hom.rms_error:.3g} px")
    track = TrackMap.from_image(args.image, hom, resolution=args.resolution)
    print(f"map: {track.road_mask.shape[1]}x{track.road_mask.shape[0]} cells of {track.resolution}, "
          f"centreline {len(track.centerline)} points, half width {track.half_width:.2f}, "
          f"{len(track.obstacles)} obstacles")
    if "synthetic_seed" in markers:
        check_against_ground_truth(int(markers["synthetic_seed"]), hom, track)
    track.save(args.out / "map.npz")
    save_sdf_figure(track, args.out / "sdf.png")

    from dsafe_agents.drivers import CenterlineDriver

    env = gym.make("DSafeMapTrack-v0", track_map=track)
    obs, info = env.reset(seed=0)
    driver = CenterlineDriver()
    driver.reset(env)
    cropper = PatchCropper.like_ego_camera(iio.imread(args.image), hom, at=track.centerline[0])
    patches, steps, collisions = [], 0, 0
    done = False
    while not done:
        obs, _, term, trunc, info = env.step(driver.act(obs, info))
        steps += 1
        collisions += info["collision"]
        done = term or trunc
        if steps % 60 == 0:
            pose = env.unwrapped.car_state()[:3]
            patches.append(np.concatenate([obs["image"], cropper.crop(pose)], axis=0))
    print(f"DSafeMapTrack-v0: lap complete {info['lap_complete']} in {steps * 0.1:.1f} s, "
          f"progress {info['progress']:.2f}, collision steps {collisions}")
    iio.imwrite(args.out / "patches.png", np.concatenate(patches, axis=1))
    print(f"wrote {args.out}/map.npz, sdf.png, patches.png (top: simulated observation, bottom: photo crop)")


def save_sdf_figure(track: TrackMap, path: Path) -> None:
    """The certificate in the style of Fig. 3 (bottom): white inside, green at the edge, blue off-road, red blocks."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from matplotlib.colors import LinearSegmentedColormap

    v = track.certificate.grid
    cmap = LinearSegmentedColormap.from_list("fig3", [(0.0, "#a9d8f5"), (0.48, "#dff1fb"), (0.5, "#2e9e4f"),
                                                      (0.55, "#ffffff"), (1.0, "#ffffff")])
    lim = float(np.abs(v).max())
    x0, x1, y0, y1 = track.extent
    fig, ax = plt.subplots(figsize=(8, 4.5), dpi=100)
    im = ax.imshow(v, origin="lower", extent=(x0, x1, y0, y1), cmap=cmap, vmin=-lim, vmax=lim)
    ax.imshow(np.where(track.obstacle_mask, 1.0, np.nan), origin="lower", extent=(x0, x1, y0, y1),
              cmap=LinearSegmentedColormap.from_list("red", ["#d62728", "#d62728"]), vmin=0, vmax=1)
    ax.plot(*track.centerline.T, lw=0.6, color="0.4")
    fig.colorbar(im, ax=ax, label="V (world units)")
    ax.set_title("safety certificate V from the photo")
    fig.tight_layout()
    fig.savefig(path)
    plt.close(fig)


if __name__ == "__main__":
    main()
