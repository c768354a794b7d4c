"""Training loops, LR schedule, EMA, latent cache, metrics, and the train / eval commands on a tiny store."""

import json
import math
import os
import re

os.environ.setdefault("SDL_VIDEODRIVER", "dummy")

import numpy as np
import pytest
import torch

from dsafe_agents.copilot import Copilot, CopilotConfig, plan_safety
from dsafe_agents.diffusion import UNetConfig
from dsafe_agents.evaluator import min_ade_k, min_aoe_k
from dsafe_agents.models import EncoderConfig, VisualAutoencoder
from dsafe_agents.training import (
    EMA,
    TrainConfig,
    WindowTensors,
    cached_latents,
    cosine_warmup_factor,
    policy_val_loss,
    reconstruction_mse,
    train_encoder,
    train_policy,
)

SMALL_UNET = UNetConfig(channels=(16, 32), n_groups=4, step_embed_dim=16)


def test_cosine_warmup_factor():
    f = [cosine_warmup_factor(s, 10, 110) for s in range(111)]
    assert f[0] == pytest.approx(0.1) and f[9] == pytest.approx(1.0)
    assert all(a >= b for a, b in zip(f[10:], f[11:], strict=False))  # cosine decay is monotone
    assert f[60] == pytest.approx(0.5) and f[110] == pytest.approx(0.0, abs=1e-12)


def test_ema_tracks_and_copies_frozen_parameters():
    m = torch.nn.Sequential(torch.nn.Linear(2, 2), torch.nn.Linear(2, 2))
    m[1].requires_grad_(False)
    ema = EMA(m, max_decay=0.9)
    assert ema.decay == pytest.approx(0.1)
    with torch.no_grad():
        for p in m.parameters():
            p.fill_(1.0)
    for _ in range(200):
        ema.update(m)
    assert ema.decay == pytest.approx(0.9)
    for p in ema.model.parameters():
        assert torch.allclose(p, torch.ones_like(p), atol=1e-6)
    assert all(torch.equal(p, torch.ones_like(p)) for p in ema.model[1].parameters())  # copied exactly
    with pytest.raises(ValueError, match="max_decay"):
        EMA(m, 1.0)


def _synthetic(n=256, t_obs=3, t_pred=6, seed=0):
    """Future steering follows the observed heading: learnable, so the validation loss must fall."""
    g = torch.Generator().manual_seed(seed)
    state = torch.randn((n, t_obs, 5), generator=g)
    steer = torch.tanh(state[:, -1, 2:3]).expand(n, t_pred)
    fut = torch.stack([steer, 0.5 * torch.ones(n, t_pred)], -1) + 0.02 * torch.randn((n, t_pred, 2), generator=g)
    return WindowTensors.from_arrays(state=state, future_action=fut, episode=torch.arange(n) // 32)


def _tiny_copilot(seed=0):
    torch.manual_seed(seed)
    return Copilot(CopilotConfig(t_obs=3, t_pred=6, use_vision=False, cond_dim=16, obs_hidden=32, unet=SMALL_UNET))


def test_train_policy_learns_and_is_reproducible():
    train, val = _synthetic(), _synthetic(seed=1)
    cfg = TrainConfig(steps=150, batch_size=64, lr=5e-3, warmup_steps=10, val_every=75, progress=False,
                      keep_best=True)
    p1 = _tiny_copilot()
    from dsafe_agents.training import fit_stats

    fit_stats(p1, train)
    before = policy_val_loss(p1, val)
    h = train_policy(p1, train, val, cfg)
    assert h["val_loss"][-1][1] < 0.7 * before
    assert [s for s, _ in h["val_loss"]] == [75, 150]
    assert h["train_windows"] == 256 and h["train_episodes"] == 8 and h["wall_s"] > 0
    assert p1.train_info["val_loss"] == h["val_loss"]
    assert h["best_val_loss"] == min(v for _, v in h["val_loss"])  # keep_best: the best EMA weights are kept
    assert policy_val_loss(p1, val) == pytest.approx(h["best_val_loss"], rel=1e-5)
    p2 = _tiny_copilot()
    train_policy(p2, train, val, cfg)
    for a, b in zip(p1.state_dict().values(), p2.state_dict().values(), strict=True):
        assert torch.equal(a, b)  # same seed, same weights
    p3 = _tiny_copilot()
    train_policy(p3, train, val, TrainConfig(**{**cfg.__dict__, "seed": 1}))
    assert not torch.equal(p1.unet.final[1].weight, p3.unet.final[1].weight)


def test_train_config_validation():
    with pytest.raises(ValueError, match="steps"):
        TrainConfig(steps=0)
    with pytest.raises(ValueError, match="lr"):
        TrainConfig(lr=0)
    with pytest.raises(ValueError, match="different lengths"):
        WindowTensors.from_arrays(state=np.zeros((4, 2, 5)), future_action=np.zeros((3, 2, 2)))


def _blobs(n, seed):
    """Images of one coloured square on grey: a structured, learnable image distribution."""
    r = np.random.default_rng(seed)
    img = np.full((n, 96, 96, 3), 110, np.uint8)
    for i in range(n):
        x, y = r.integers(0, 64, 2)
        img[i, y : y + 32, x : x + 32] = r.integers(0, 255, 3)
    return img


def test_train_encoder_reduces_reconstruction_error():
    torch.manual_seed(0)
    model = VisualAutoencoder(EncoderConfig(latent_dim=16, channels=(8, 8, 16, 16)))
    tr, va = _blobs(64, 0), _blobs(16, 1)
    before = reconstruction_mse(model, va)
    h = train_encoder(model, tr, va, TrainConfig(steps=100, batch_size=16, lr=3e-3, warmup_steps=5, val_every=50,
                                                 progress=False))
    after = reconstruction_mse(model, va)
    assert after < 0.7 * before
    assert h["val_mse"][-1][1] == pytest.approx(after)


def test_obstacle_weighted_mse():
    from dsafe_agents.training.loop import obstacle_mask, reconstruction_errors, weighted_mse

    img = np.full((1, 96, 96, 3), 102, np.uint8)
    img[0, 10:14, 20:24] = (220, 20, 20)  # a 4x4 obstacle
    img[0, 70:80, 45:50] = (20, 40, 220)  # the blue car is not an obstacle
    x = torch.as_tensor(img).permute(0, 3, 1, 2).float() / 255
    assert int(obstacle_mask(x).sum()) == 16
    rec = x.clone()
    rec[:, :, 10:14, 20:24] = 0.4  # erase the obstacle
    plain = float(((rec - x) ** 2).mean())
    assert float(weighted_mse(rec, x, 1.0)) == pytest.approx(plain)
    assert float(weighted_mse(rec, x, 30.0)) == pytest.approx(30 * plain)
    model = VisualAutoencoder(EncoderConfig(latent_dim=4, channels=(4, 4, 4, 4)))
    e = reconstruction_errors(model, img)
    assert e["obstacle_mse"] > 0 and e["mse"] > 0


def test_latent_cache_hit(tmp_path, monkeypatch):
    import dsafe_agents.training.data as data

    enc = VisualAutoencoder(EncoderConfig(latent_dim=4, channels=(4, 4, 4, 4)))
    imgs = _blobs(5, 0)
    z = cached_latents(enc, "k", imgs, "s", tmp_path)
    assert z.shape == (5, 4) and len(list(tmp_path.glob("latents-*.npy"))) == 1
    monkeypatch.setattr(data, "encode_images", lambda *a, **k: pytest.fail("re-encoded despite the cache"))
    assert np.array_equal(cached_latents(enc, "k", imgs, "s", tmp_path), z)


def test_min_ade_aoe_on_hand_made_plans():
    true = torch.tensor([[[1.0, 0.0], [2.0, 0.0]]])  # (1, T=2, 2)
    pred = torch.stack([true[0] + torch.tensor([0.0, 3.0]), true[0] + torch.tensor([0.0, 1.0])])[None]
    assert min_ade_k(pred, true).tolist() == pytest.approx([1.0])  # best of K: the one 1 unit away
    th_true = torch.tensor([[math.pi - 0.05, -math.pi + 0.05]])
    th_pred = torch.tensor([[[-math.pi + 0.05, math.pi - 0.05], [0.0, 0.0]]])
    assert min_aoe_k(th_pred, th_true).tolist() == pytest.approx([0.1], abs=1e-5)  # the ±π wrap
    with pytest.raises(ValueError, match=r"\(B, K, T, 2\)"):
        min_ade_k(true, true)


def test_plan_safety_on_a_hand_made_track():
    from dsafe_env.certificate import SafetyCertificate
    from dsafe_env.obstacles import Obstacle

    mask = np.zeros((21, 41), bool)
    mask[5:16, :] = True  # a straight road |y - 10| <= 5 on a grid of resolution 1 from (0, 0)
    cert = SafetyCertificate.from_mask(mask, (0.0, 0.0), 1.0)
    obs = [Obstacle(x=30.0, y=10.0, heading=0.0, length=2.0, width=2.0)]
    xs = np.arange(0, 25, 5.0)
    plans = np.stack([
        np.stack([xs, np.full(5, 10.0)], -1),        # down the middle, stops short of the block: safe
        np.stack([xs, np.linspace(10, 19, 5)], -1),  # drifts off the road
        np.stack([xs + 10, np.full(5, 10.0)], -1),   # drives into the block
    ])
    s = plan_safety(plans, mask, cert, obs, collision_margin=1.2)
    assert s["off_road"].tolist() == [False, True, False]
    assert s["collision"].tolist() == [False, False, True]


@pytest.fixture(scope="module")
def tiny_store(tmp_path_factory):
    from conftest import centerline_store

    return centerline_store(tmp_path_factory.mktemp("store") / "tiny.zarr", episodes=3, max_steps=50)


def test_train_and_eval_commands_on_a_tiny_store(tiny_store, tmp_path, capsys, usage_error):
    from dsafe_agents.cli import main

    out, cache = tmp_path / "runs", str(tmp_path / "cache")
    common = ["--train-steps", "12", "--val-every", "6", "--val-fraction", "0.34", "--no-progress"]
    assert main(["train", "encoder", "--data", str(tiny_store), "--out", str(out / "enc"), "--batch-size", "8",
                 *common]) == 0
    assert (out / "enc" / "reconstructions.png").stat().st_size > 0
    enc = json.loads((out / "enc" / "metrics.json").read_text())
    assert enc["val_images"] == 50 and 0 < enc["val_mse"] < 1
    pol = ["--encoder", str(out / "enc" / "encoder.pt"), "--latent-cache", cache, "--channels", "16", "32",
           "--t-obs", "4", "--t-pred", "6", *common]
    assert main(["train", "copilot", "--data", str(tiny_store), "--out", str(out / "cop"), *pol]) == 0
    assert main(["train", "evaluator", "--data", str(tiny_store), "--out", str(out / "ev"), *pol]) == 0
    assert len(list((tmp_path / "cache").glob("*.npy"))) == 1  # latents computed once, reused
    info = json.loads((out / "ev" / "metrics.json").read_text())
    assert info["val_episodes"] and info["train_windows"] == 100 and info["config"]["t_pred"] == 6
    capsys.readouterr()
    ev = ["--data", str(tiny_store), "--latent-cache", cache, "--windows", "6", "--no-progress"]
    assert main(["eval", "evaluator", "--checkpoint", str(out / "ev" / "evaluator.pt"), *ev,
                 "--out", str(out / "ev")]) == 0
    text = capsys.readouterr().out
    assert "minADE-15" in text and "minAOE-15" in text and "sampling time" in text
    m = json.loads((out / "ev" / "eval_evaluator.json").read_text())
    assert (out / "ev" / "evaluator_samples.png").stat().st_size > 0
    assert m["windows"] == 6 and m["minADE_K"] >= 0 and m["minAOE_K"] >= 0 and m["episodes"] == info["val_episodes"]
    assert m["safe_windows"] + m["unsafe_windows"] == m["windows"] and 0 <= m["forecast_exits_safe"] <= 1
    assert main(["eval", "copilot", "--checkpoint", str(out / "cop" / "copilot.pt"), *ev, "--samples", "3"]) == 0
    text = capsys.readouterr().out
    assert "collision rate" in text and "off-road rate" in text
    err = usage_error(["eval", "copilot", "--checkpoint", str(out / "ev" / "evaluator.pt"), *ev])
    assert re.search(r"evaluator\.pt.*'evaluator'.*expected 'copilot'", err)
    assert "--encoder is required" in usage_error(["train", "copilot", "--data", str(tiny_store), "--out",
                                                   str(out / "x"), *common])
    assert not (out / "x").exists()


# the run dies by a real SIGKILL right after the n-th EMA update (inside step n), then exits with the signal
KILL_AFTER_UPDATE = """
import os, signal, sys
from dsafe_agents.training.schedule import EMA
orig, calls = EMA.update, [0]
def update(self, model):
    orig(self, model)
    calls[0] += 1
    if calls[0] == int(sys.argv[1]):
        os.kill(os.getpid(), getattr(signal, sys.argv[2]))
EMA.update = update
from dsafe_agents.cli import main
sys.exit(main(sys.argv[3:]))
"""


def _resume_args(store):
    return ["train", "copilot", "--data", str(store), "--no-vision", "--channels", "16", "32", "--t-obs", "4",
            "--t-pred", "6", "--train-steps", "20", "--batch-size", "16", "--val-every", "5", "--val-fraction", "0.34",
            "--checkpoint-every", "5", "--no-progress"]


@pytest.fixture(scope="module")
def resume_ref(tiny_store, tmp_path_factory):
    """The uninterrupted run the resumed ones must match."""
    from dsafe_agents.cli import main

    ref = tmp_path_factory.mktemp("ref")
    assert main([*_resume_args(tiny_store), "--out", str(ref)]) == 0
    assert not (ref / "train_state.pt").exists()  # removed once the final files are written
    return ref


def _same_checkpoint_weights(a, b):
    sa, sb = Copilot.load(a).state_dict(), Copilot.load(b).state_dict()
    return list(sa) == list(sb) and all(torch.equal(sa[k], sb[k]) for k in sa)


def test_train_killed_by_sigkill_and_rerun_ends_on_the_same_weights(tiny_store, resume_ref, tmp_path, usage_error):
    import subprocess
    import sys

    from dsafe_agents.cli import main

    args, ref, out = _resume_args(tiny_store), resume_ref, tmp_path / "run"
    env = {**os.environ, "SDL_VIDEODRIVER": "dummy"}
    r = subprocess.run([sys.executable, "-c", KILL_AFTER_UPDATE, "13", "SIGKILL", *args, "--out", str(out)],
                       env=env, capture_output=True, text=True, timeout=300)
    assert r.returncode == -9, r.stderr
    assert [p.name for p in out.iterdir()] == ["train_state.pt"]  # the output folder exists, with the state
    assert torch.load(out / "train_state.pt", weights_only=True)["step"] == 10
    err = usage_error([*args, "--lr", "0.01", "--out", str(out)])
    assert re.search(r"train_state\.pt: .* config\.lr is 0\.003 there and 0\.01 here.*--restart", err), err
    assert main([*args, "--out", str(out)]) == 0  # the same command again continues after step 10
    assert _same_checkpoint_weights(out / "copilot.pt", ref / "copilot.pt")  # bit-identical
    m, m_ref = (json.loads((d / "metrics.json").read_text()) for d in (out, ref))
    assert m["resumed_at"] == [10] and m["train_loss"] == m_ref["train_loss"] and m["val_loss"] == m_ref["val_loss"]
    assert not (out / "train_state.pt").exists()


def test_train_interrupted_saves_its_step_and_resume_flags(tiny_store, resume_ref, tmp_path, sigint_at_update, capsys,
                                                          usage_error):
    from dsafe_agents.cli import main

    args, ref, out = _resume_args(tiny_store), resume_ref, tmp_path / "run"
    assert re.search(r"no saved training state .*train_state\.pt", usage_error([*args, "--resume", "--out", str(out)]))
    assert not out.exists()
    sigint_at_update(12)  # Ctrl-C inside step 12
    assert main([*args, "--out", str(out)]) == 130
    assert "SIGINT after step 12 of 20" in capsys.readouterr().err
    sigint_at_update(None)
    assert torch.load(out / "train_state.pt", weights_only=True)["step"] == 12
    assert main([*args, "--resume", "--out", str(out)]) == 0
    assert _same_checkpoint_weights(out / "copilot.pt", ref / "copilot.pt")
    assert json.loads((out / "metrics.json").read_text())["resumed_at"] == [12]
    sigint_at_update(12)
    assert main([*args, "--out", str(out)]) == 130
    sigint_at_update(None)
    assert main([*args, "--restart", "--out", str(out)]) == 0  # starts over: no resume
    assert "resumed_at" not in json.loads((out / "metrics.json").read_text())
    assert _same_checkpoint_weights(out / "copilot.pt", ref / "copilot.pt")
