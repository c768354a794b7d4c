"""Track maps from a (synthetic) top-down photograph: segmentation, SDF, centreline, obstacles, bad input."""

import numpy as np
import pytest
import torch

from dsafe_env.certificate import SafetyCertificate
from dsafe_env.real.homography import Homography
from dsafe_env.real.synthetic import SyntheticTrackConfig, synthetic_track_photo
from dsafe_env.real.track_map import SegmentationConfig, TrackMap

RES = 0.5


@pytest.fixture(scope="module")
def photo():
    return synthetic_track_photo(SyntheticTrackConfig(noise_std=14.0), seed=3)


@pytest.fixture(scope="module")
def track(photo):
    return TrackMap.from_image(photo.image, photo.homography, resolution=RES)


def grid_points(m: TrackMap) -> np.ndarray:
    h, w = m.road_mask.shape
    xs = m.origin[0] + m.resolution * np.arange(w)
    ys = m.origin[1] + m.resolution * np.arange(h)
    return np.stack(np.broadcast_arrays(xs[None, :], ys[:, None]), axis=-1)


def iou(a: np.ndarray, b: np.ndarray) -> float:
    return float((a & b).sum() / (a | b).sum())


def test_segmentation_matches_ground_truth_mask(photo, track):
    assert iou(track.segmentation.drivable, photo.drivable_px()) >= 0.95
    assert iou(track.segmentation.obstacles, photo.obstacle_px) >= 0.8
    # the world-grid drivable mask against the analytic one
    p = grid_points(track)
    truth = photo.road_sdf(p) > 0
    for ob in photo.obstacles:
        truth &= ob.signed_distance(p) >= 0
    assert iou(track.road_mask & ~track.obstacle_mask, truth) >= 0.95


def test_sdf_matches_analytic_within_a_cell_without_obstacles():
    ph = synthetic_track_photo(SyntheticTrackConfig(num_obstacles=0, noise_std=14.0), seed=4)
    m = TrackMap.from_image(ph.image, ph.homography, resolution=RES)
    cert = m.certificate
    assert isinstance(cert, SafetyCertificate)
    err = np.abs(cert.grid - ph.road_sdf(grid_points(m)))
    assert err.max() <= RES


def test_sdf_with_obstacles_matches_on_the_drivable_surface(photo, track):
    # inside the drivable set, the distance to its edge is the min of the road's and the blocks' distances
    p = grid_points(track)
    analytic = np.minimum(photo.road_sdf(p), np.min([ob.signed_distance(p) for ob in photo.obstacles], axis=0))
    inside = analytic > 0
    assert np.abs(track.certificate.grid - analytic)[inside].max() <= 1.2 * RES
    assert np.median(np.abs(track.certificate.grid - analytic)[inside]) < 0.5 * RES


def test_certificate_queries_are_the_simulators(track):
    cert = track.certificate
    pts = track.centerline[::25] + 0.3
    v_np = cert.value(pts)
    p = torch.tensor(pts, requires_grad=True)
    v = cert.value_torch(p)
    v.sum().backward()
    np.testing.assert_allclose(v.detach().numpy(), v_np, atol=1e-5)
    np.testing.assert_allclose(p.grad.numpy(), cert.gradient(pts), atol=1e-4)
    assert np.all(v_np > 0)


def test_centerline_half_width_and_obstacles(photo, track):
    c = track.centerline
    assert np.abs(photo.centerline_distance(c)).max() <= RES
    # counter-clockwise, starting at the lowest point
    area2 = np.sum(c[:, 0] * np.roll(c[:, 1], -1) - np.roll(c[:, 0], -1) * c[:, 1])
    assert area2 > 0
    assert c[0, 1] <= c[:, 1].min() + 1e-9
    assert abs(track.half_width - photo.half_width) <= RES
    assert len(track.obstacles) == len(photo.obstacles) > 0
    for ob in photo.obstacles:
        d = min(np.hypot(o.x - ob.x, o.y - ob.y) for o in track.obstacles)
        assert d < RES
    assert all(abs(o.length * o.width - 12.0) < 6.0 for o in track.obstacles)


def test_collision_margin_grows_obstacles_and_clearance(track):
    ob = track.obstacles[0]
    ahead = np.array([ob.x, ob.y]) + 3.0 * np.array([np.cos(ob.heading), np.sin(ob.heading)])
    clearance = track.obstacle_clearance(ahead)
    assert 0.5 < clearance < 1.5 + RES
    assert track.build_certificate(0.0).value(ahead) > 0
    assert track.build_certificate(2.0).value(ahead) < 0
    assert np.isinf(track.obstacle_clearance(np.array([1e6, 0.0])))


def test_direction_start_point_and_explicit_centerline(photo):
    m = TrackMap.from_image(photo.image, photo.homography, resolution=1.0, direction="cw", start_point=(0.0, 35.0))
    c = m.centerline
    area2 = np.sum(c[:, 0] * np.roll(c[:, 1], -1) - np.roll(c[:, 0], -1) * c[:, 1])
    assert area2 < 0 and np.hypot(*(c[0] - [0.0, 35.0])) < 2.0
    given = photo.centerline[::3]
    m2 = TrackMap.from_image(photo.image, photo.homography, resolution=1.0, centerline=given)
    np.testing.assert_array_equal(m2.centerline, given)


def test_save_load_round_trip(track, tmp_path):
    track.save(tmp_path / "map.npz")
    back = TrackMap.load(tmp_path / "map.npz")
    np.testing.assert_array_equal(back.certificate.grid, track.certificate.grid)
    np.testing.assert_array_equal(back.centerline, track.centerline)
    assert [o.as_array().tolist() for o in back.obstacles] == [o.as_array().tolist() for o in track.obstacles]
    np.testing.assert_allclose(back.homography.matrix, track.homography.matrix)


def test_orthographic_scale_and_file_path(tmp_path):
    import imageio.v3 as iio

    # a ring of tape drawn directly in pixels: 0.5 units per pixel, north up
    v, u = np.mgrid[0:160, 0:200]
    r = np.hypot(u - 100, v - 80)
    img = np.full((160, 200, 3), 180, dtype=np.uint8)
    img[((r > 30) & (r < 33)) | ((r > 60) & (r < 63))] = (35, 80, 200)
    iio.imwrite(tmp_path / "ring.png", img)
    m = TrackMap.from_image(tmp_path / "ring.png", 0.5, resolution=0.5)
    centre = np.array([100.5 * 0.5, (160 - 80.5) * 0.5])
    radii = np.linalg.norm(m.centerline - centre, axis=1)
    assert np.abs(radii - 46.5 * 0.5).max() < 1.0
    assert abs(m.half_width - 13.5 * 0.5) < 0.75


def test_no_drivable_region_is_a_clear_error(photo):
    floor = np.full((120, 160, 3), 180, dtype=np.uint8)
    with pytest.raises(ValueError, match="no tape"):
        TrackMap.from_image(floor, 1.0, resolution=1.0)
    floor[:, 70:74] = (35, 80, 200)  # one straight line: encloses nothing
    with pytest.raises(ValueError, match="no drivable region"):
        TrackMap.from_image(floor, 1.0, resolution=1.0)
    on_tape = photo.centerline[0] + [0.0, -(photo.half_width + photo.config.tape_width / 2)]
    with pytest.raises(ValueError, match="on tape"):
        TrackMap.from_image(photo.image, photo.homography, resolution=1.0, seed_points=[on_tape])
    with pytest.raises(ValueError, match="outside"):
        TrackMap.from_image(photo.image, photo.homography, resolution=1.0, seed_points=[[1e4, 0.0]])
    island = [[0.0, 0.0]]  # a valid enclosed region, but not a loop: no centreline can be traced
    with pytest.raises(ValueError, match="not a loop"):
        TrackMap.from_image(photo.image, photo.homography, resolution=1.0, seed_points=island)


def test_bad_arguments(photo, track):
    with pytest.raises(ValueError, match="resolution"):
        TrackMap.from_image(photo.image, photo.homography, resolution=0.0)
    with pytest.raises(ValueError, match="uint8"):
        TrackMap.from_image(photo.image.astype(float), photo.homography, resolution=1.0)
    with pytest.raises(ValueError, match="does not exist"):
        TrackMap.from_image("/nonexistent/photo.png", photo.homography, resolution=1.0)
    with pytest.raises(ValueError, match="tape_tolerance"):
        SegmentationConfig(tape_tolerance=-1)
    with pytest.raises(ValueError, match="outside the map"):
        track.check_inside(np.array([1e5, 0.0]))
    with pytest.raises(ValueError, match="collision_margin"):
        track.build_certificate(-1.0)
    assert isinstance(track.homography, Homography)


def test_bundled_example_photo_and_markers():
    """examples/real_track: a JPEG of the synthetic photo and four hand-clicked markers."""
    import json
    from pathlib import Path

    here = Path(__file__).resolve().parents[1] / "examples" / "real_track"
    markers = json.loads((here / "markers.json").read_text())
    hom = Homography.from_correspondences(np.array(markers["world"]), np.array(markers["pixel"]))
    m = TrackMap.from_image(here / "track.jpg", hom, resolution=RES)
    truth = synthetic_track_photo(seed=markers["synthetic_seed"])
    assert iou(m.segmentation.drivable, truth.drivable_px()) >= 0.95
    assert len(m.obstacles) == len(truth.obstacles)
    # the clicked markers give a homography within a pixel of the true one on the track
    pts = truth.centerline
    assert np.abs(hom.world_to_pixel(pts) - truth.homography.world_to_pixel(pts)).max() < 1.0


def test_map_from_photo_command(tmp_path, capsys):
    from pathlib import Path

    from dsafe_agents.cli import main

    here = Path(__file__).resolve().parents[1] / "examples" / "real_track"
    out = tmp_path / "map.npz"
    assert main(["map-from-photo", str(here / "track.jpg"), "--markers", str(here / "markers.json"),
                 "--resolution", "1.0", "--out", str(out)]) == 0
    m = TrackMap.load(out)
    assert m.resolution == 1.0 and len(m.obstacles) == 4
    assert Homography.load(out.with_suffix(".homography.json")).matrix.shape == (3, 3)
    # a wrong tape colour: a clear message and exit code 2, nothing written
    bad = tmp_path / "bad.npz"
    assert main(["map-from-photo", str(here / "track.jpg"), "--scale", "0.25", "--tape-color", "0,200,0",
                 "--out", str(bad)]) == 2
    err = capsys.readouterr().err
    assert err.startswith("dsafe map-from-photo: error: ") and "no tape pixel" in err and not bad.exists()
