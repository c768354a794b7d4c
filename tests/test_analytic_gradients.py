"""The guidance's written-out gradients (rollout adjoint, certificate slope, Eq. 5 and 12) against autograd."""

from types import SimpleNamespace

import gymnasium as gym
import numpy as np
import pytest
import torch

import dsafe_env  # noqa: F401  (registers the envs)
from dsafe_agents.controller import SharedAutonomyConfig
from dsafe_agents.copilot import Copilot
from dsafe_agents.guidance import (
    Guidance,
    GuidanceConfig,
    PlanEstimate,
    SafetyTerm,
    SmoothnessTerm,
    make_guidance,
    safety_cost,
)
from dsafe_agents.shipped import DEFAULTS_DIR, verify_shipped
from dsafe_agents.surrogate import BicycleModel
from dsafe_env import certificate, kinematics
from dsafe_env.certificate import SafetyCertificate
from dsafe_env.kinematics import BicycleParams, bicycle_rollout, bicycle_rollout_vjp

# the kinks of relu and of the speed's floor at 0 are exercised, and every term of the model is non-zero
PARAMS = BicycleParams(steer_lag=0.6, accel=100.0, brake=200.0, drag=0.05, understeer=2e-3, accel_falloff=0.03)
TOLERANCE = {torch.float64: {"rtol": 1e-9, "atol": 1e-9}, torch.float32: {"rtol": 1e-4, "atol": 1e-4}}
AMIN, AMAX = torch.tensor([-1.0, -0.8]), torch.tensor([1.0, 1.2])  # a per-channel affine action normaliser


def unnormalize(x):
    return (x + 1) / 2 * (AMAX - AMIN) + AMIN


def close(actual, expected, dtype=torch.float32):
    """Equal to tolerance, the absolute part relative to the largest entry (the gradients span many scales)."""
    tol = TOLERANCE[dtype]
    scale = float(expected.abs().max()) or 1.0
    torch.testing.assert_close(actual, expected, rtol=tol["rtol"], atol=tol["atol"] * scale)


def states_and_plans(dtype, n=8, t=15, seed=0):
    """Model states from standstill to high speed, and plans that brake hard (the speed hits 0), coast with
    ``a_v = 0`` exactly (relu's kink) and push past the limits."""
    gen = torch.Generator().manual_seed(seed)
    q0 = torch.randn(n, 5, generator=gen, dtype=dtype)
    q0[:, 3] = torch.linspace(0.0, 35.0, n, dtype=dtype)
    a = torch.rand(n, t, 2, generator=gen, dtype=dtype) * 3 - 1.5
    a[: n // 2, : t // 2, 1] = -1.0
    a[0, :, 1] = 0.0
    return q0, a


def autograd_vjp(fn, actions, grad):
    x = actions.detach().clone().requires_grad_(True)
    with torch.enable_grad():
        (g,) = torch.autograd.grad((fn(x)[..., : grad.shape[-1]] * grad).sum(), x)
    return g


@pytest.mark.parametrize("dtype", [torch.float64, torch.float32])
@pytest.mark.parametrize("channels", [5, 2])
def test_the_rollout_adjoint_is_autograds_vjp(dtype, channels):
    q0, a = states_and_plans(dtype)
    a = a.clamp(-1, 1)  # the kinematic model itself takes commands in range
    states = bicycle_rollout(q0, a, PARAMS)
    stopped = states[..., 3] == 0
    assert stopped.any() and (~stopped).any()  # both sides of the speed's floor
    grad = torch.randn(*states.shape[:-1], channels, generator=torch.Generator().manual_seed(1), dtype=dtype)
    ref = autograd_vjp(lambda x: bicycle_rollout(q0, x, PARAMS), a, grad)
    out = bicycle_rollout_vjp(q0, a, PARAMS, grad)
    close(out, ref, dtype)
    close(bicycle_rollout_vjp(q0, a, PARAMS, grad, states=states), ref, dtype)
    assert out.dtype == dtype and not out.requires_grad
    with pytest.raises(ValueError, match="grad_states"):
        bicycle_rollout_vjp(q0, a, PARAMS, torch.zeros(*states.shape[:-1], 6, dtype=dtype))


def test_the_compiled_numpy_rollout_is_the_torch_rollout():
    """Numpy arrays run the rollout in a compiled loop, tensors vectorised: the same states, broadcast alike."""
    q0, a = states_and_plans(torch.float64, n=12)
    a = a.clamp(-1, 1)
    a[5:, :, 0] = 1.0  # steer past the wheels' limit
    ref = bicycle_rollout(q0, a, PARAMS)
    out = bicycle_rollout(q0.numpy(), a.numpy(), PARAMS)
    assert isinstance(out, np.ndarray) and out.shape == (12, 15, 5)
    close(torch.from_numpy(out), ref, torch.float64)
    one_start = bicycle_rollout(q0[3].numpy(), a.reshape(3, 4, 15, 2).numpy(), PARAMS)  # (5,) against (3, 4, T, 2)
    close(torch.from_numpy(one_start), bicycle_rollout(q0[3].expand(12, 5), a, PARAMS).reshape(3, 4, 15, 5),
          torch.float64)


def test_read_only_and_broadcast_inputs_reuse_the_warmed_up_kernels():
    """A controller warms the compiled loops up once; read-only or broadcast inputs (views numba would type as a
    second layout, compiled at the first such call of a drive) run the same compiled kernels."""
    kinematics.warm_up_kernels()
    certificate.warm_up_kernels()
    kernels = (kinematics._rollout_kernel, kinematics._rollout_vjp_kernel, certificate._bilinear_kernel)
    compiled = [len(kernel.signatures) for kernel in kernels]
    q0 = np.broadcast_to(np.array([0.0, 0.0, 0.3, 20.0, 0.0]), (3, 5))  # read-only
    a = np.full((3, 4, 2), 0.5)
    a.flags.writeable = False
    states = bicycle_rollout(q0, a, PARAMS)
    states.flags.writeable = False
    bicycle_rollout_vjp(q0, a, PARAMS, np.ones((3, 4, 2)), states=states)
    cert = SafetyCertificate(np.ones((3, 3), dtype=np.float32), (0.0, 0.0), 1.0, -1.0)
    assert cert.value(np.broadcast_to(np.array([0.5, 0.5]), (4, 2))).tolist() == [1.0] * 4
    assert [len(kernel.signatures) for kernel in kernels] == compiled


@pytest.mark.parametrize("with_prev", [True, False])
def test_the_plan_rollouts_vjp_clips_like_autograd_and_sums_broadcast_plans(with_prev):
    dtype = torch.float64
    model = BicycleModel(PARAMS).requires_grad_(False)
    gen = torch.Generator().manual_seed(2)
    _, a = states_and_plans(dtype)
    state = torch.tensor([1.0, -2.0, 0.3, 20.0, 4.0], dtype=dtype)
    prev = torch.tensor([0.4, -0.2], dtype=dtype) if with_prev else None
    beyond = a.abs() > 1
    assert beyond.any() and (~beyond).any()
    poses, vjp = model.plan_rollout(state, prev)(a.numpy())
    close(torch.from_numpy(poses), model.rollout(state, a, prev), dtype)  # the same rollout as the torch one
    for channels in (3, 2):
        grad = torch.randn(*poses.shape[:-1], channels, generator=gen, dtype=dtype)
        ref = autograd_vjp(lambda x: model.rollout(state, x, prev), a, grad)
        out = torch.from_numpy(vjp(grad.numpy()))
        close(out, ref, dtype)
        assert torch.all(out[beyond] == 0)
    # one plan from several states, and a batch of one plan: the gradient is summed as autograd sums it
    states = state.expand(4, 5).clone()
    states[:, 3] = torch.tensor([0.0, 5.0, 15.0, 40.0], dtype=dtype)
    for plan in (a[1], a[1:2]):
        poses, vjp = model.plan_rollout(states, prev)(plan.numpy())
        grad = torch.randn(*poses.shape[:-1], 2, generator=gen, dtype=dtype)
        out = vjp(grad.numpy())
        assert out.shape == plan.shape
        close(torch.from_numpy(out), autograd_vjp(lambda x: model.rollout(states, x, prev), plan, grad), dtype)
    with pytest.raises(ValueError, match="grad_poses"):
        vjp(np.zeros((*poses.shape[:-1], 4)))
    with pytest.raises(ValueError, match="state must be finite"):
        model.plan_rollout(torch.tensor([0.0, float("nan"), 0.0, 1.0, 0.0]))
    with pytest.raises(ValueError, match="actions must have shape"):
        model.plan_rollout(state)(np.zeros(15))


def road(res=0.5):
    """A drivable strip |y| < 5 along x in (-20, 60), on a grid that ends at x = 70: rollouts can leave it."""
    xs = np.arange(-30, 70 + res, res)
    ys = np.arange(-15, 15 + res, res)
    mask = (np.abs(ys)[:, None] < 5) & (xs[None, :] > -20) & (xs[None, :] < 60)
    return SafetyCertificate.from_mask(mask, (xs[0], ys[0]), res)


@pytest.mark.parametrize("dtype", [torch.float64, torch.float32])
def test_the_certificates_slope_is_autograds_inside_and_zero_outside(dtype):
    cert = road()
    gen = torch.Generator().manual_seed(3)
    p = torch.rand(400, 2, generator=gen, dtype=dtype) * torch.tensor([120.0, 40.0], dtype=dtype) - torch.tensor(
        [40.0, 20.0], dtype=dtype)
    corners = torch.tensor([[-30.0, -15.0], [70.0, 15.0], [12.5, 0.5], [70.0, 0.0], [float("nan"), 0.0]], dtype=dtype)
    p = torch.cat([p, corners])  # grid samples, the grid's far edges and a NaN
    x = p.clone().requires_grad_(True)
    v_ref = cert.value_torch(x)
    v_ref.sum().backward()
    v, grad = (torch.from_numpy(t).to(dtype) for t in cert.value_and_gradient(p.numpy()))
    close(v, v_ref.detach(), dtype)
    close(grad, x.grad, dtype)
    x_min, x_max, y_min, y_max = cert.extent
    outside = ~((p[:, 0] >= x_min) & (p[:, 0] <= x_max) & (p[:, 1] >= y_min) & (p[:, 1] <= y_max))
    assert outside.sum() > 10 and torch.all(v[outside] == cert.outside_value) and torch.all(grad[outside] == 0)
    assert torch.all(grad[~outside].abs().sum(-1) > 0)  # the SDF slopes everywhere on the grid


def estimate(x: torch.Tensor) -> PlanEstimate:
    """``x`` as the guidance terms take it."""
    return Guidance([], unnormalize).estimate(x)


def autograd_safety_gradient(term: SafetyTerm, plan: PlanEstimate) -> np.ndarray:
    """The reference: autograd of Eq. 5's ``J_safe`` summed over the plans."""
    x = torch.from_numpy(plan.x).float().requires_grad_(True)
    with torch.enable_grad():
        j = safety_cost(term.certificate, term.dynamics, term.state, term.unnormalize(x), term.prev_action, term.hinge)
        (g,) = torch.autograd.grad(j.sum(), x)
    return g.double().numpy()


def autograd_smoothness_gradient(term: SmoothnessTerm, plan: PlanEstimate) -> np.ndarray:
    x = torch.from_numpy(plan.x).float().requires_grad_(True)
    with torch.enable_grad():
        a = term.unnormalize(x)
        s = (a[..., 1:, :] - a[..., :-1, :]).pow(2).sum(dim=(-1, -2))
        if term.continue_from is not None:
            s = s + (a[..., 0, :] - term.continue_from).pow(2).sum(dim=-1)
        (g,) = torch.autograd.grad(s.sum(), x)
    return g.double().numpy()


def safety_term(state, prev, hinge, dynamics=None):
    return SafetyTerm(road(), dynamics or BicycleModel(PARAMS).requires_grad_(False), state, unnormalize, 10,
                      scale=0.2, normalize=True, prev_action=prev, hinge=hinge)


# fast towards the grid's end, slow and braking to a standstill, fast across the road's edge
STATES = [[50.0, 0.0, 0.0, 35.0, 0.0], [0.0, 1.0, 0.2, 3.0, 0.5], [10.0, -3.0, -0.6, 25.0, -5.0]]


@pytest.mark.parametrize("state", STATES)
@pytest.mark.parametrize("prev", [None, [0.5, -0.3]])
@pytest.mark.parametrize("hinge", [None, 2.0])
def test_the_safety_gradient_is_autograds(state, prev, hinge):
    st = torch.tensor(state)
    term = safety_term(st, None if prev is None else torch.tensor(prev), hinge)
    x = torch.randn(8, 15, 2, generator=torch.Generator().manual_seed(4)) * 0.8
    x[:4, :6, 1] = -1.0  # brake to a standstill ...
    x[4:, :, 0] *= 2.0  # ... and steer past the limit
    g = term.gradient(estimate(x))
    ref = autograd_safety_gradient(term, estimate(x))
    assert g.shape == x.shape and g.dtype == np.float64 and float(np.abs(ref).max()) > 0
    close(torch.from_numpy(g), torch.from_numpy(ref))


def test_the_safety_gradient_covers_the_kinks_it_is_tested_on():
    """The cases above reach every branch: clipped commands, standstill, positions off the grid, both sides of
    the hinge."""
    x = torch.randn(8, 15, 2, generator=torch.Generator().manual_seed(4)) * 0.8
    x[:4, :6, 1] = -1.0
    x[4:, :, 0] *= 2.0
    a = unnormalize(x)
    assert (a.abs() > 1).any()
    model, cert = BicycleModel(PARAMS).requires_grad_(False), road()
    poses = torch.stack([model.rollout(torch.tensor(s), a) for s in STATES])
    v = cert.value_torch(poses[..., :2])
    assert (v == cert.outside_value).any() and (v > 2.0).any() and ((v <= 2.0) & (v > cert.outside_value)).any()
    assert (poses[..., 1:, :2] == poses[..., :-1, :2]).all(-1).any()  # a step at speed 0: the car stands still


def test_a_surrogate_without_the_adjoint_is_differentiated_by_autograd():
    model = BicycleModel(PARAMS).requires_grad_(False)
    st = torch.tensor(STATES[2])
    x = torch.randn(8, 15, 2, generator=torch.Generator().manual_seed(5))
    stand_in = SimpleNamespace(rollout=model.rollout)  # duck-typed: rollout only
    close(*(torch.from_numpy(safety_term(st, None, 2.0, dyn).gradient(estimate(x))) for dyn in (stand_in, model)))


@pytest.mark.parametrize("continue_from", [None, [0.3, -0.5]])
@pytest.mark.parametrize("horizon", [15, 1])
def test_the_smoothness_gradient_is_autograds(continue_from, horizon):
    cont = None if continue_from is None else torch.tensor(continue_from)
    term = SmoothnessTerm(unnormalize, weight=0.15, continue_from=cont)
    x = torch.randn(8, horizon, 2, generator=torch.Generator().manual_seed(6))
    ref = torch.from_numpy(autograd_smoothness_gradient(term, estimate(x)))
    close(torch.from_numpy(term.gradient(estimate(x))), ref)
    assert float(ref.abs().max()) > 0 or (continue_from is None and horizon == 1)
    close(torch.from_numpy(term(estimate(x), 3)), -0.15 * ref)


@pytest.fixture(scope="module")
def shipped_replan():
    """A state on a DSafeCarRacing-v0 track with the car under way, its certificate, the shipped copilot and
    surrogate."""
    env = gym.make("DSafeCarRacing-v0")
    obs, _ = env.reset(seed=0)
    for _ in range(30):
        obs, *_ = env.step(np.array([0.0, 0.5], np.float32))
    cert = env.unwrapped.certificate
    env.close()
    return obs["state"].astype(np.float32), cert, Copilot.load(verify_shipped(DEFAULTS_DIR / "copilot.pt")), \
        BicycleModel.default()


@pytest.mark.parametrize("prev", [None, [0.2, 0.4]])
def test_the_shipped_guidance_equals_its_autograd_reference(shipped_replan, monkeypatch, prev):
    state, cert, copilot, dyn = shipped_replan
    config, hinge = SharedAutonomyConfig().guidance, SharedAutonomyConfig().margin.hinge
    assert config.scale > 0 and config.smoothness > 0 and hinge is not None
    x = torch.rand(8, copilot.config.t_pred, 2, generator=torch.Generator().manual_seed(7)) * 2.4 - 1.2
    guidance = make_guidance(config, cert, dyn, state, copilot.unnormalize_actions, copilot.schedule.K,
                             prev_action=prev, continue_from=prev, hinge=hinge)
    k = copilot.schedule.K // 2
    out = guidance(x, x, k)
    safety = make_guidance(GuidanceConfig(scale=config.scale, normalize=False, smoothness=0.0, pace=0.0), cert, dyn,
                           state, copilot.unnormalize_actions, copilot.schedule.K, prev_action=prev, hinge=hinge)
    assert float(safety(x, x, k).abs().max()) > 0  # the safety term pushes some plan
    monkeypatch.setattr(SafetyTerm, "gradient", autograd_safety_gradient)
    monkeypatch.setattr(SmoothnessTerm, "gradient", autograd_smoothness_gradient)
    ref = guidance(x, x, k)
    torch.testing.assert_close(out, ref, rtol=1e-4, atol=1e-5)
    assert guidance.skipped_steps == 0
