"""Homography from point correspondences (paper Sec. III-B): exact, noisy, degenerate, io."""

import numpy as np
import pytest

from dsafe_env.real.homography import Homography

H_TRUE = np.array([[8.0, 1.2, 100.0], [-0.6, -7.5, 640.0], [1.5e-3, 2.5e-3, 1.0]])


def region(n: int = 20) -> np.ndarray:
    g = np.linspace(0.0, 60.0, n)
    return np.stack(np.meshgrid(g, g), axis=-1).reshape(-1, 2)


@pytest.mark.parametrize("n", [4, 12])
def test_recovers_known_homography_from_exact_points(n):
    rng = np.random.default_rng(n)
    h = Homography(H_TRUE)
    w = rng.uniform(0, 60, (n, 2))
    est = Homography.from_correspondences(w, h.world_to_pixel(w))
    np.testing.assert_allclose(est.matrix, h.matrix, rtol=1e-8, atol=1e-9)
    assert est.rms_error < 1e-8
    np.testing.assert_allclose(est.world_to_pixel(region()), h.world_to_pixel(region()), atol=1e-7)


def test_noisy_points_least_squares_and_refinement():
    rng = np.random.default_rng(1)
    h = Homography(H_TRUE)
    w = rng.uniform(0, 60, (40, 2))
    sigma = 0.5
    p = h.world_to_pixel(w) + rng.normal(0, sigma, (40, 2))
    est = Homography.from_correspondences(w, p)
    dlt = Homography.from_correspondences(w, p, refine=False)
    # the fit's residual is about the noise, and the refined fit's is no larger than the algebraic one's
    assert 0.5 * sigma < est.rms_error < 1.5 * sigma
    assert est.rms_error <= dlt.rms_error + 1e-12
    # the estimated map is much closer to the truth than the noise on a single point
    err = np.linalg.norm(est.world_to_pixel(region()) - h.world_to_pixel(region()), axis=1)
    assert err.mean() < 0.5 * sigma and err.max() < 1.5 * sigma
    np.testing.assert_allclose(est.reprojection_error(w, p).mean(), np.linalg.norm(
        est.world_to_pixel(w) - p, axis=1).mean())


def test_round_trip_and_jacobian():
    h = Homography(H_TRUE)
    w = region(7)
    np.testing.assert_allclose(h.pixel_to_world(h.world_to_pixel(w)), w, atol=1e-9)
    p = np.array([13.0, 42.0])
    eps = 1e-6
    num = np.stack([(h.world_to_pixel(p + e) - h.world_to_pixel(p - e)) / (2 * eps) for e in np.eye(2) * eps], 1)
    np.testing.assert_allclose(h.jacobian(p), num, rtol=1e-6)


def test_from_scale_is_north_up_orthographic():
    h = Homography.from_scale(0.5, image_height=100, origin=(10.0, 20.0))
    # centre of the bottom-left pixel, and of the top-right pixel of a 200-wide image
    np.testing.assert_allclose(h.world_to_pixel([10.25, 20.25]), [0.0, 99.0])
    np.testing.assert_allclose(h.world_to_pixel([10.0 + 99.75, 20.0 + 49.75]), [199.0, 0.0])
    with pytest.raises(ValueError, match="scale"):
        Homography.from_scale(0.0, 100)


@pytest.mark.parametrize(
    "world, match",
    [
        ([[0, 0], [1, 1], [2, 2], [0, 5]], "collinear"),
        ([[0, 0], [1, 1], [2, 2], [3, 3], [4, 4]], "all collinear"),
        ([[0, 0], [0, 0], [2, 2], [0, 5]], "repeated"),
        ([[0, 0], [1, 0], [0, 1]], "at least 4"),
        ([[0, 0], [1, 0], [0, 1], [np.nan, 1]], "non-finite"),
    ],
)
def test_degenerate_correspondences_raise(world, match):
    w = np.asarray(world, dtype=float)
    p = np.nan_to_num(w) * 10 + [[0.0, 0.0]] + np.arange(len(w))[:, None] * [0.0, 0.0]
    with pytest.raises(ValueError, match=match):
        Homography.from_correspondences(w, p)


def test_pixel_side_degenerate_and_mismatched():
    w = np.array([[0, 0], [10, 0], [10, 10], [0, 10]], dtype=float)
    with pytest.raises(ValueError, match="pixel_pts.*collinear"):
        Homography.from_correspondences(w, np.array([[0, 0], [1, 1], [2, 2], [0, 7]], dtype=float))
    with pytest.raises(ValueError, match="same length"):
        Homography.from_correspondences(w, w[:3])
    with pytest.raises(ValueError, match=r"shape \(N, 2\)"):
        Homography.from_correspondences(w[:, :1], w)
    with pytest.raises(ValueError, match="singular"):
        Homography(np.ones((3, 3)))


def test_save_load(tmp_path):
    rng = np.random.default_rng(2)
    w = rng.uniform(0, 60, (6, 2))
    est = Homography.from_correspondences(w, Homography(H_TRUE).world_to_pixel(w))
    est.save(tmp_path / "h.json")
    back = Homography.load(tmp_path / "h.json")
    np.testing.assert_array_equal(back.matrix, est.matrix)
    assert back.rms_error == est.rms_error
