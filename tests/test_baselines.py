"""LSTM-GMM and BET baselines: shared interface, two-mode overfitting, k-means, losses, checkpoints, bad input."""

import os

os.environ.setdefault("SDL_VIDEODRIVER", "dummy")

import pytest
import torch

from dsafe_agents.baselines import (
    LSTMGMM,
    BaselineConfig,
    BehaviorTransformer,
    BETConfig,
    LSTMGMMConfig,
    focal_loss,
    kmeans,
)
from dsafe_agents.loading import load_baseline
from dsafe_agents.training import TrainConfig, WindowTensors, train_baseline

T_OBS, T_PRED = 3, 4


def _two_modes(n=256, seed=0):
    """Windows whose plan is steer +0.7 or -0.7 (throttle 0.3) with equal chance, whatever the state."""
    g = torch.Generator().manual_seed(seed)
    state = torch.randn((n, T_OBS, 5), generator=g)
    sign = (torch.rand(n, generator=g) < 0.5).float() * 2 - 1
    fut = torch.stack([0.7 * sign[:, None].expand(n, T_PRED), torch.full((n, T_PRED), 0.3)], -1)
    fut = fut + 0.02 * torch.randn(fut.shape, generator=g)
    past = torch.rand((n, T_OBS, 2), generator=g) * 2 - 1
    # widen the action range so that the two modes are not at the normalisation's edges
    fut[0], fut[1] = torch.tensor([-1.0, -1.0]), torch.tensor([1.0, 1.0])
    return WindowTensors.from_arrays(state=state, past_action=past, future_action=fut)


def _cfg(cls, role="copilot", **kw):
    return cls(role=role, t_obs=T_OBS, t_pred=T_PRED, use_vision=False, use_action_history=role == "evaluator", **kw)


FAST = TrainConfig(steps=300, batch_size=64, lr=3e-3, warmup_steps=20, val_every=0, progress=False)


def _window(data, i=5):
    return {k: v[i] for k, v in data.batch(slice(None)).items() if k in ("state", "past_action")}


def test_lstm_gmm_puts_weight_on_both_modes():
    data = _two_modes()
    torch.manual_seed(0)
    model = LSTMGMM(_cfg(LSTMGMMConfig, num_modes=5, hidden=32, num_layers=1))
    hist = train_baseline(model, data, None, FAST)
    assert hist["train_loss"][-1][1] < hist["train_loss"][0][1] - 0.5
    w = _window(data)
    weights = model.mode_weights(w)
    _, mean, _ = model.mixture(model._window(w)[0])
    steer = model.unnormalize_actions(mean[0].reshape(-1, T_PRED, 2))[..., 0].mean(-1)  # (M,) mean steer per mode
    right, left = float(weights[steer > 0.5].sum()), float(weights[steer < -0.5].sum())
    assert right > 0.25 and left > 0.25, (weights, steer)
    s = model.sample(w, n=400, generator=torch.Generator().manual_seed(1))
    frac = float((s[..., 0].mean(-1) > 0).float().mean())
    assert 0.3 < frac < 0.7
    assert s.shape == (400, T_PRED, 2) and s.abs().max() <= 1.0 + 1e-6


def test_bet_samples_cover_both_modes():
    data = _two_modes()
    torch.manual_seed(0)
    model = BehaviorTransformer(_cfg(BETConfig, num_bins=4, d_model=32, num_layers=1, num_heads=2))
    train_baseline(model, data, None, FAST)
    s = model.sample(_window(data), n=400, generator=torch.Generator().manual_seed(1))
    mean_steer = s[..., 0].mean(-1)
    near_right = ((mean_steer - 0.7).abs() < 0.15).float().mean()
    near_left = ((mean_steer + 0.7).abs() < 0.15).float().mean()
    assert near_right > 0.25 and near_left > 0.25 and near_right + near_left > 0.9, (near_right, near_left)
    assert (s[..., 1] - 0.3).abs().mean() < 0.1


def test_kmeans_finds_separated_clusters():
    g = torch.Generator().manual_seed(0)
    centres = torch.tensor([[0.0, 0.0], [5.0, 5.0], [-5.0, 5.0]])
    x = torch.cat([c + 0.1 * torch.randn((50, 2), generator=g) for c in centres])
    c, labels = kmeans(x, 3, generator=torch.Generator().manual_seed(3))
    d = torch.cdist(centres, c).min(1).values
    assert d.max() < 0.1
    assert len(set(labels[:50].tolist())) == 1 and len(set(labels.tolist())) == 3
    with pytest.raises(ValueError, match="k must be an integer"):
        kmeans(x, 0)


def test_focal_loss_hand_computed():
    logits = torch.log(torch.tensor([[0.5, 0.25, 0.25], [0.1, 0.8, 0.1]]))
    target = torch.tensor([0, 1])
    want_ce = -(torch.log(torch.tensor(0.5)) + torch.log(torch.tensor(0.8))) / 2
    assert torch.isclose(focal_loss(logits, target, 0.0), want_ce)
    want = -(0.5**2 * torch.log(torch.tensor(0.5)) + 0.2**2 * torch.log(torch.tensor(0.8))) / 2
    assert torch.isclose(focal_loss(logits, target, 2.0), want)


@pytest.mark.parametrize("cls,ccls", [(LSTMGMM, LSTMGMMConfig), (BehaviorTransformer, BETConfig)])
def test_same_interface_and_checkpoint_round_trip(tmp_path, cls, ccls):
    data = _two_modes(64)
    model = cls(_cfg(ccls, role="evaluator"))
    train_baseline(model, data, data, TrainConfig(steps=3, batch_size=16, val_every=0, progress=False))
    w = _window(data)
    g = lambda: torch.Generator().manual_seed(7)  # noqa: E731
    a = model.sample(w, n=5, generator=g())
    assert a.shape == (5, T_PRED, 2)
    # the past actions may come as action_window instead, as for the diffusion evaluator
    b = model.sample({"state": w["state"]}, w["past_action"], n=5, generator=g())
    assert torch.equal(a, b)
    batched = model.sample({k: torch.stack([v, v]) for k, v in w.items()}, n=5, generator=g())
    assert batched.shape == (2, 5, T_PRED, 2)
    path = model.save(tmp_path / "m.pt")
    back = load_baseline(path, role="evaluator")
    assert type(back) is cls and back.config == model.config and back.train_info["train_windows"] == 64
    assert torch.equal(back.sample(w, n=5, generator=g()), a)
    with pytest.raises(ValueError, match="expected a 'copilot'"):
        load_baseline(path, role="copilot")
    with pytest.raises(ValueError, match="past actions"):
        model.sample({"state": w["state"]}, n=2)
    with pytest.raises(ValueError, match=r"state window: expected \(t_obs=3, 5\)"):
        model.sample({"state": torch.zeros(4, 5), "past_action": w["past_action"]})
    with pytest.raises(ValueError, match="n must be an integer"):
        model.sample(w, n=0)


def test_wrong_files_and_configs(tmp_path):
    from dsafe_agents.copilot import Copilot, CopilotConfig
    from dsafe_agents.diffusion import UNetConfig

    p = Copilot(CopilotConfig(t_obs=3, t_pred=4, use_vision=False, unet=UNetConfig(channels=(8, 16), n_groups=4)))
    p.save(tmp_path / "c.pt")
    with pytest.raises(ValueError, match="'dsafe-diffusion-policy' checkpoint, expected 'dsafe-baseline-policy'"):
        load_baseline(tmp_path / "c.pt")
    (tmp_path / "junk.pt").write_bytes(b"not a checkpoint")
    with pytest.raises(ValueError, match="junk.pt: not a readable checkpoint"):
        load_baseline(tmp_path / "junk.pt")
    with pytest.raises(ValueError, match="use_action_history must be False"):
        BaselineConfig(role="copilot", use_action_history=True)
    with pytest.raises(ValueError, match="role must be one of"):
        LSTMGMMConfig(role="driver")
    with pytest.raises(ValueError, match="num_modes must be an integer >= 1, got 0"):
        LSTMGMMConfig(num_modes=0)
    with pytest.raises(ValueError, match="num_heads .3. must divide d_model .64."):
        BETConfig(num_heads=3)
    with pytest.raises(ValueError, match="needs a BETConfig"):
        BehaviorTransformer(LSTMGMMConfig())
