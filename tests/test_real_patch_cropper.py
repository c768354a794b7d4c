"""Rotated patch cropping from the global photograph (paper Sec. III-B)."""

import numpy as np
import pytest

from dsafe_env.real.homography import Homography
from dsafe_env.real.patch_cropper import PatchCropper

RED, GREEN, BLUE = (230, 20, 20), (20, 220, 20), (20, 20, 230)
CENTRE = np.array([40.0, 30.0])
ARROW = 0.6  # world heading of the drawn arrow


def perspective_homography() -> Homography:
    # 4 px per unit, image rows downwards (mirrored w.r.t. the world), a little keystone
    world = np.array([[0, 0], [80, 0], [80, 60], [0, 60]], dtype=float)
    pixel = np.array([[0, 240], [320, 240], [300, 0], [20, 0]], dtype=float)
    return Homography.from_correspondences(world, pixel)


@pytest.fixture(scope="module")
def photo():
    """A grey floor with an arrow at CENTRE: blue tail, red head, green dot on the arrow's right."""
    h = perspective_homography()
    v, u = np.mgrid[0:240, 0:320].astype(float)
    w = h.pixel_to_world(np.stack([u, v], axis=-1))
    d = np.array([np.cos(ARROW), np.sin(ARROW)])
    right = np.array([d[1], -d[0]])
    img = np.full((240, 320, 3), 128, dtype=np.uint8)
    for offset, color in ((3.0 * d, RED), (-3.0 * d, BLUE), (3.0 * right, GREEN)):
        img[np.linalg.norm(w - (CENTRE + offset), axis=-1) < 1.2] = color
    return img, h


def centroid(patch: np.ndarray, color) -> np.ndarray:
    rows, cols = np.nonzero(np.all(np.abs(patch.astype(int) - color) < 40, axis=-1))
    assert len(rows) > 10, f"colour {color} not in the patch"
    return np.array([rows.mean(), cols.mean()])


@pytest.mark.parametrize("interpolation", ["bilinear", "nearest"])
def test_arrow_points_up_and_right_is_right(photo, interpolation):
    img, h = photo
    crop = PatchCropper(img, h, patch_size=60, output_size=96, interpolation=interpolation)
    patch = crop.crop(np.array([*CENTRE, ARROW]))
    assert patch.shape == (96, 96, 3) and patch.dtype == np.uint8
    head, tail, right = centroid(patch, RED), centroid(patch, BLUE), centroid(patch, GREEN)
    mid = 47.5
    assert head[0] < mid - 10 and tail[0] > mid + 10  # head up, tail down
    assert abs(head[1] - mid) < 3 and abs(tail[1] - mid) < 3  # on the vertical through the centre
    assert right[1] > mid + 10 and abs(right[0] - mid) < 3  # the car's right is the patch's right
    # 60 photo pixels (15 world units at 4 px/unit) span 96 output pixels: 3 units = 19.2 px
    assert abs((tail[0] - head[0]) / 2 - 19.2) < 2.0


def test_heading_rotates_the_patch(photo):
    img, h = photo
    crop = PatchCropper(img, h)
    # facing 90 degrees left of the arrow, the arrow points to the car's right
    patch = crop.crop(np.array([*CENTRE, ARROW + np.pi / 2]))
    head, tail = centroid(patch, RED), centroid(patch, BLUE)
    assert head[1] > 57 and tail[1] < 38 and abs(head[0] - tail[0]) < 3
    # facing backwards, the arrow points down; heading wraps
    patch = crop.crop(np.array([*CENTRE, ARROW + np.pi - 2 * np.pi]))
    assert centroid(patch, RED)[0] > 57


def test_anchor_row_places_the_pose(photo):
    img, h = photo
    crop = PatchCropper(img, h, anchor_row=76)
    patch = crop.crop(np.array([*(CENTRE - 3.0 * np.array([np.cos(ARROW), np.sin(ARROW)])), ARROW]))
    tail = centroid(patch, BLUE)  # the pose sits on the tail
    assert abs(tail[0] - 76) < 2 and abs(tail[1] - 47.5) < 2


def test_bad_input(photo):
    img, h = photo
    crop = PatchCropper(img, h, fill=(1, 2, 3))
    with pytest.raises(ValueError, match="outside the 320x240 photograph"):
        crop.crop(np.array([500.0, 30.0, 0.0]))
    with pytest.raises(ValueError, match="finite"):
        crop.crop(np.array([np.nan, 30.0, 0.0]))
    corner = crop.crop(np.array([0.5, 0.5, 0.0]))  # partly off the photo: filled
    assert np.any(np.all(corner == (1, 2, 3), axis=-1))
    with pytest.raises(ValueError, match="patch_size"):
        PatchCropper(img, h, patch_size=1)
    with pytest.raises(ValueError, match="uint8"):
        PatchCropper(img.astype(float), h)
    with pytest.raises(ValueError, match="interpolation"):
        PatchCropper(img, h, interpolation="cubic")
    with pytest.raises(ValueError, match="anchor_row"):
        PatchCropper(img, h, anchor_row=200)


def test_like_ego_camera_matches_the_simulated_observation():
    """On the synthetic photo, the cropper's tape lines sit where DSafeMapTrack-v0's road edges are."""
    import gymnasium as gym

    import dsafe_env  # noqa: F401
    from dsafe_env.real.synthetic import synthetic_track_photo

    photo = synthetic_track_photo(seed=0)  # the photo DSafeMapTrack-v0's default map is segmented from
    env = gym.make("DSafeMapTrack-v0")
    obs, _ = env.reset(seed=0, options={"start_index": 100})
    pose = env.unwrapped.car_state()[:3]
    crop = PatchCropper.like_ego_camera(photo.image, photo.homography, at=pose[:2]).crop(pose)
    row = 40
    sim_road = np.nonzero(np.all(obs["image"][row] == (102, 102, 102), axis=-1))[0]
    tape = np.nonzero(np.all(np.abs(crop[row].astype(int) - (35, 80, 200)) < 60, axis=-1))[0]
    assert len(sim_road) > 10 and len(tape) >= 2
    # tape lies just outside the road, on both sides, within two pixels (1 world unit)
    assert abs(tape[tape < 48].max() - (sim_road.min() - 1)) <= 2.5
    assert abs(tape[tape > 48].min() - (sim_road.max() + 1)) <= 2.5
