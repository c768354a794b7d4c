"""The safety certificate V: SDF construction and its numpy / torch queries."""

import numpy as np
import pytest
import torch
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy.ndimage import distance_transform_edt

from dsafe_env.certificate import SafetyCertificate, signed_distance_grid


def disc_certificate(radius=10.0, res=0.25, half=16.0):
    """A disc of drivable surface centred at the origin: V(p) = radius - |p| analytically."""
    n = int(round(2 * half / res)) + 1
    xs = -half + res * np.arange(n)
    X, Y = np.meshgrid(xs, xs)
    mask = np.hypot(X, Y) < radius
    return SafetyCertificate.from_mask(mask, (-half, -half), res), radius, res


def test_disc_matches_analytic_sdf_within_a_cell():
    cert, r, res = disc_certificate()
    rng = np.random.default_rng(0)
    p = rng.uniform(-14, 14, size=(2000, 2))
    err = np.abs(cert.value(p) - (r - np.hypot(p[:, 0], p[:, 1])))
    assert err.max() < res


def test_signed_distance_matches_two_scipy_transforms():
    rng = np.random.default_rng(1)
    mask = rng.random((60, 70)) < 0.6
    mask[0, 0], mask[0, 1] = True, False
    ref = np.where(mask, distance_transform_edt(mask) - 0.5, 0.5 - distance_transform_edt(~mask)) * 0.5
    np.testing.assert_allclose(signed_distance_grid(mask, 0.5), ref, atol=1e-5)


def test_zero_crossing_on_the_edge():
    mask = np.zeros((20, 20), bool)
    mask[:, :10] = True  # edge between columns 9 and 10, i.e. at x = 9.5 cells
    cert = SafetyCertificate.from_mask(mask, (0.0, 0.0), 1.0)
    assert cert.value(np.array([9.5, 10.0])) == pytest.approx(0.0, abs=1e-6)
    assert cert.value(np.array([9.0, 10.0])) > 0 > cert.value(np.array([10.0, 10.0]))


def test_numpy_and_torch_agree_and_outside_value():
    cert, _, _ = disc_certificate()
    rng = np.random.default_rng(2)
    p = rng.uniform(-20, 20, size=(7, 11, 2))  # includes points outside the grid
    v_np = cert.value(p)
    v_t = cert.value_torch(torch.tensor(p, dtype=torch.float64)).numpy()
    np.testing.assert_allclose(v_np, v_t, atol=1e-5)
    outside = (np.abs(p) > 16).any(axis=-1)
    assert outside.any() and np.all(v_np[outside] == cert.outside_value)


@settings(max_examples=40, deadline=None)
@given(st.floats(-13, 13), st.floats(-13, 13))
def test_torch_gradient_equals_finite_difference(x, y):
    cert, _, res = disc_certificate()
    p = torch.tensor([[x, y]], dtype=torch.float64, requires_grad=True)
    cert.value_torch(p).sum().backward()
    h = 1e-5
    # central difference, with the step kept inside the cell so both sides use the same bilinear patch
    fd = []
    for d in range(2):
        e = np.zeros(2)
        e[d] = h
        q = np.array([x, y])
        f = (cert.value(q + e) - cert.value(q - e)) / (2 * h)
        fd.append(f)
    cell = (np.array([x, y]) + 16) / res
    near_cell_edge = np.abs(cell - np.round(cell)) < 1e-3
    grad = p.grad.numpy()[0]
    for d in range(2):
        if not near_cell_edge[d]:
            assert grad[d] == pytest.approx(fd[d], abs=1e-4)
    np.testing.assert_allclose(grad, cert.gradient(np.array([x, y])), atol=1e-6)


def test_outside_and_nan_positions_get_zero_gradient():
    cert, _, _ = disc_certificate()
    p = torch.tensor([[100.0, 0.0], [float("nan"), 0.0]], dtype=torch.float64, requires_grad=True)
    v = cert.value_torch(p)
    v.sum().backward()
    assert torch.all(v == cert.outside_value)
    assert torch.all(p.grad == 0)


def test_bad_construction_is_refused():
    with pytest.raises(ValueError, match="resolution"):
        SafetyCertificate.from_mask(np.eye(4, dtype=bool), (0, 0), 0.0)
    with pytest.raises(ValueError, match="no drivable"):
        SafetyCertificate.from_mask(np.zeros((4, 4), bool), (0, 0), 1.0)
    with pytest.raises(ValueError, match="outside_value"):
        SafetyCertificate(np.zeros((3, 3)), (0, 0), 1.0, outside_value=1.0)
    cert, _, _ = disc_certificate()
    with pytest.raises(ValueError, match=r"\(\.\.\., 2\)"):
        cert.value(np.zeros((3, 3)))


def test_state_dict_round_trip():
    cert, _, _ = disc_certificate()
    back = SafetyCertificate.from_state_dict(cert.state_dict())
    p = np.array([[1.0, 2.0], [-5.0, 3.0]])
    np.testing.assert_array_equal(back.value(p), cert.value(p))
