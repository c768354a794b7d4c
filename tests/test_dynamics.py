"""The kinematic surrogate F_hat: equation, gradients, fitting against the simulator, files."""

import gymnasium as gym
import numpy as np
import pytest
import torch

import dsafe_env  # noqa: F401
from dsafe_agents.drivers import CenterlineDriver
from dsafe_agents.surrogate import BicycleModel, FitConfig, fit_bicycle, pose_errors, window_starts
from dsafe_env.kinematics import BicycleParams, bicycle_rollout, bicycle_step, model_state


def test_numpy_and_torch_rollouts_agree_and_steering_sign():
    p = BicycleParams()
    q0 = model_state(np.array([0.0, 0.0, 0.0, 10.0, 0.0]))
    right = np.tile([1.0, 0.0], (10, 1))
    out_np = bicycle_rollout(q0, right, p)
    out_t = bicycle_rollout(torch.tensor(q0), torch.tensor(right), p)
    np.testing.assert_allclose(out_np, out_t.numpy(), atol=1e-12)
    assert out_np[-1, 2] < 0 and out_np[-1, 1] < 0  # a_s = +1 turns right (clockwise)


def test_the_wheels_turn_no_further_than_the_steering_limit():
    p = BicycleParams(steer_max=0.96, steer_lag=1.0)  # the shipped gain: 0.4 rad is reached at |a_s| = 0.42
    q0 = model_state(np.array([0.0, 0.0, 0.0, 10.0, 0.0]))
    plans = np.stack([np.tile([a, 0.0], (8, 1)) for a in (0.3, 0.5, 1.0, -1.0)])
    q = bicycle_rollout(np.broadcast_to(q0, (4, 5)), plans, p)
    np.testing.assert_allclose(q[:, :, 4], np.array([-0.288, -0.4, -0.4, 0.4])[:, None] * np.ones(8))
    np.testing.assert_allclose(q[1], q[2])  # half and full lock: the same path
    stepped = bicycle_step(np.broadcast_to(q0, (4, 5)), plans[:, 0], p)
    np.testing.assert_allclose(stepped[:, 4], q[:, 0, 4])
    torch_q = bicycle_rollout(torch.tensor(np.broadcast_to(q0, (4, 5)).copy()), torch.tensor(plans), p)
    np.testing.assert_allclose(torch_q.numpy(), q, atol=1e-12)
    with pytest.raises(ValueError, match="steer_limit"):
        BicycleParams(steer_limit=0.0)
    stopped = BicycleModel(p).rollout(torch.tensor([0.0, 0.0, 0.0, 0.0, 0.0]), torch.zeros(1, 2),
                                      prev_action=torch.tensor([1.0, 0.0]))
    assert float(stopped[0, 2]) == 0.0  # a stopped car does not turn, whatever its wheels
    model = BicycleModel.default()
    assert model.steer_limit == pytest.approx(0.4) and model.to_params().steer_limit == pytest.approx(0.4)


def test_the_unrolled_rollout_is_the_step_applied_t_times():
    p = BicycleParams(steer_lag=0.3, understeer=2e-3, accel_falloff=0.04)
    rng = np.random.default_rng(1)
    q0 = np.stack([model_state(np.array([1.0, -2.0, 0.4, v, 0.0]), 0.1) for v in (0.0, 8.0, 30.0)])
    actions = rng.uniform(-1, 1, (3, 25, 2))
    q, steps = q0, []
    for k in range(25):
        q = bicycle_step(q, actions[:, k], p)
        steps.append(q)
    np.testing.assert_allclose(bicycle_rollout(q0, actions, p), np.stack(steps, axis=1), rtol=1e-10, atol=1e-9)
    np.testing.assert_allclose(bicycle_rollout(torch.tensor(q0), torch.tensor(actions), p).numpy(),
                               np.stack(steps, axis=1), rtol=1e-10, atol=1e-9)


def test_a_loaded_model_is_frozen_and_can_be_refitted(tmp_path):
    BicycleModel(BicycleParams(accel=30.0)).save(tmp_path / "m.json")
    m = BicycleModel.load(tmp_path / "m.json")
    plan = torch.zeros(1, 10, 2, requires_grad=True)
    state = torch.tensor([0.0, 0.0, 0.0, 10.0, 0.0])
    m.rollout(state, plan)[..., 0].sum().backward()
    assert plan.grad is not None and all(q.grad is None for q in m.parameters())  # grads reach the plan only
    m.requires_grad_(True)
    m.rollout(state, torch.ones(1, 10, 2))[..., 0].sum().backward()
    assert m.log_accel.grad is not None and float(m.log_accel.grad) != 0.0


def test_rollout_broadcasts_one_state_over_many_plans():
    m = BicycleModel()
    plans = torch.zeros(7, 15, 2)
    out = m.rollout(torch.tensor([1.0, 2.0, 0.5, 10.0, 0.0]), plans)
    assert out.shape == (7, 15, 3)
    np.testing.assert_allclose(out[0].detach().numpy(), out[6].detach().numpy())


def test_autograd_gradient_equals_finite_differences():
    m = BicycleModel(BicycleParams(understeer=1e-3, accel_falloff=0.03))
    state = torch.tensor([0.0, 0.0, 0.3, 20.0, 1.0], dtype=torch.float64)
    plan = torch.tensor(np.random.default_rng(0).uniform(-0.5, 0.5, (1, 12, 2)), dtype=torch.float64)

    def f(a):
        out = m.rollout(state, a, torch.tensor([0.2, 0.0], dtype=torch.float64))
        return (out[..., 0] * 0.3 + out[..., 1] ** 2 * 0.01 + torch.sin(out[..., 2])).sum()

    a = plan.clone().requires_grad_(True)
    f(a).backward()
    fd = torch.zeros_like(plan)
    h = 1e-6
    for idx in np.ndindex(*plan.shape):
        e = torch.zeros_like(plan)
        e[idx] = h
        fd[idx] = (f(plan + e) - f(plan - e)) / (2 * h)
    np.testing.assert_allclose(a.grad.numpy(), fd.detach().numpy(), rtol=1e-4, atol=1e-6)


def _recorded(seeds, steps=300):
    rng = np.random.default_rng(0)
    states, actions, ends = [], [], []
    for seed in seeds:
        env = gym.make("DSafeCarRacing-v0", num_obstacles=0)
        driver = CenterlineDriver(target_speed=float(rng.uniform(20, 35)))
        obs, info = env.reset(seed=seed)
        driver.reset(env)
        noise = np.zeros(2)
        for _ in range(steps):
            noise = 0.9 * noise + 0.1 * rng.normal(0, 0.3, 2)
            a = np.clip(driver.act(obs, info) + noise, -1, 1).astype(np.float32)
            states.append(obs["state"].astype(np.float64))
            actions.append(a)
            obs, _, term, trunc, info = env.step(a)
            if term or trunc:
                break
        ends.append(len(states))
    return np.array(states), np.array(actions), np.array(ends)


def test_fitted_surrogate_matches_the_simulator_on_held_out_episodes():
    s, a, e = _recorded([0, 1, 2, 3])
    sv, av, ev = _recorded([10, 11])
    model = fit_bicycle(s, a, e, FitConfig(iterations=250, seed=0))
    fitted, _ = pose_errors(model, sv, av, window_starts(ev, 15), 15)
    default, _ = pose_errors(BicycleModel(), sv, av, window_starts(ev, 15), 15)
    # smooth driving: the fitted surrogate is well within 3 units after 1.5 s, and twice as good as the default
    assert fitted[:, -1].mean() < 3.0
    assert fitted[:, -1].mean() < 0.5 * default[:, -1].mean()


def test_power_limited_acceleration_is_identified_from_its_own_rollouts():
    truth = BicycleParams(accel=90.0, accel_falloff=0.03, steer_max=0.9, steer_lag=0.6)
    rng = np.random.default_rng(1)
    actions = np.clip(rng.normal(0.1, 0.5, (2000, 2)), -1, 1)
    actions[:, 0] *= 0.3
    q, states = model_state(np.array([0.0, 0.0, 0.0, 5.0, 0.0])), []
    for a in actions:  # env states [x, y, theta, vx, vy] of one long drive under the true model
        states.append([q[0], q[1], q[2], q[3] * np.cos(q[2]), q[3] * np.sin(q[2])])
        q = bicycle_rollout(q, a[None], truth)[0]
    states = np.array(states)
    model = fit_bicycle(states, actions, np.array([len(states)]), FitConfig(iterations=300, lr=0.05, seed=0))
    p = model.to_params()
    assert 0.015 < p.accel_falloff < 0.06  # a constant-acceleration fit cannot reach this
    # faster means less acceleration: the fitted model reproduces the falloff
    fast = model_state(np.array([0.0, 0.0, 0.0, 60.0, 0.0]))
    slow = model_state(np.array([0.0, 0.0, 0.0, 5.0, 0.0]))
    gas = np.array([[0.0, 1.0]])
    assert bicycle_rollout(fast, gas, p)[0, 3] - 60.0 < 0.5 * (bicycle_rollout(slow, gas, p)[0, 3] - 5.0)


def test_save_load_round_trip_and_bad_files(tmp_path):
    m = BicycleModel(BicycleParams(accel=33.0, steer_lag=0.3, understeer=2e-4))
    path = tmp_path / "bicycle.json"
    m.save(path, report={"note": "test"})
    back = BicycleModel.load(path)
    for k, v in m.to_params().as_dict().items():
        assert getattr(back.to_params(), k) == pytest.approx(v, rel=1e-9)
    (tmp_path / "bad.json").write_text("{not json")
    with pytest.raises(ValueError, match="bad.json"):
        BicycleModel.load(tmp_path / "bad.json")
    (tmp_path / "other.json").write_text('{"kind": "unet"}')
    with pytest.raises(ValueError, match="not a bicycle"):
        BicycleModel.load(tmp_path / "other.json")
    (tmp_path / "old.json").write_text('{"kind": "bicycle", "format_version": 99, "params": {}}')
    with pytest.raises(ValueError, match="format version"):
        BicycleModel.load(tmp_path / "old.json")


def test_bad_input():
    m = BicycleModel()
    with pytest.raises(ValueError, match="state"):
        m.rollout(torch.zeros(4), torch.zeros(3, 2))
    with pytest.raises(ValueError, match="actions"):
        m.rollout(torch.zeros(5), torch.zeros(3))
    with pytest.raises(ValueError, match="NaN"):
        m.rollout(torch.tensor([0.0, float("nan"), 0, 0, 0]), torch.zeros(3, 2))
    with pytest.raises(ValueError, match="steer_lag"):
        BicycleParams(steer_lag=0.0)
    with pytest.raises(ValueError, match="horizon"):
        FitConfig(horizon=0)


def test_fit_dynamics_command_on_a_collected_store(tmp_path, capsys):
    from dsafe_agents.cli import main
    from dsafe_agents.data.collect import collect

    store = tmp_path / "demo.zarr"
    collect(store, ["expert"], episodes=3, seed=0, progress=False)
    out = tmp_path / "bicycle.json"
    assert main(["fit-dynamics", "--data", str(store), "--out", str(out), "--iterations", "60",
                 "--val-fraction", "0.34"]) == 0
    text = capsys.readouterr().out
    assert "after 1.5 s" in text and "after 3 s" in text
    model = BicycleModel.load(out)
    import json

    report = json.loads(out.read_text())["report"]
    assert report["episodes"] == 3
    assert report["fitted_pos_err_1.5s_mean"] < report["default_pos_err_1.5s_mean"]
    assert model.to_params() != BicycleParams()
