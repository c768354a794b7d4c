"""Visual encoder, evaluator / copilot: windows, sampling, reproducibility, checkpoints and bad input."""

import os
import sys

os.environ.setdefault("SDL_VIDEODRIVER", "dummy")

import numpy as np
import pytest
import torch

from dsafe_agents.controller.config import RuntimeConfig
from dsafe_agents.copilot import Copilot, CopilotConfig
from dsafe_agents.diffusion import UNetConfig
from dsafe_agents.evaluator import Evaluator, EvaluatorConfig
from dsafe_agents.loading import load_policy
from dsafe_agents.models import EncoderConfig, VisualAutoencoder
from dsafe_agents.models.checkpoint import save_checkpoint
from dsafe_agents.policy import Normalizer, state_features

SMALL = {"cond_dim": 16, "obs_hidden": 32, "latent_dim": 8, "unet": UNetConfig(channels=(16, 32), n_groups=4)}


def window(t_obs, d=8, batch=None, rng=0, actions=True):
    r = np.random.default_rng(rng)
    lead = () if batch is None else (batch,)
    w = {
        "state": r.normal(size=(*lead, t_obs, 5)).astype(np.float32),
        "latent": r.normal(size=(*lead, t_obs, d)).astype(np.float32),
    }
    if actions:
        w["past_action"] = r.uniform(-1, 1, size=(*lead, t_obs, 2)).astype(np.float32)
    return w


@pytest.fixture
def evaluator():
    torch.manual_seed(0)
    stats = Normalizer.identity(8)
    stats.action_min = torch.tensor([-1.0, -0.5])
    stats.action_max = torch.tensor([1.0, 1.0])
    return Evaluator(EvaluatorConfig(t_obs=6, t_pred=9, **SMALL), stats).eval()


@pytest.fixture
def copilot():
    torch.manual_seed(1)
    return Copilot(CopilotConfig(t_obs=4, t_pred=5, **SMALL)).eval()


def test_paper_defaults():
    e, c = EvaluatorConfig(), CopilotConfig()
    assert (e.t_obs, e.t_pred, e.use_action_history, e.latent_dim, e.num_diffusion_steps) == (20, 30, True, 128, 50)
    assert (c.t_obs, c.t_pred, c.use_action_history) == (10, 15, False)
    with pytest.raises(ValueError, match="observations only"):
        CopilotConfig(use_action_history=True)
    with pytest.raises(ValueError, match="t_pred"):
        EvaluatorConfig(t_pred=0)


def test_sample_shapes_units_and_batching(evaluator):
    g = torch.Generator().manual_seed(0)
    w = window(6)
    a = evaluator.sample(w, n=7, generator=g)
    assert a.shape == (7, 9, 2)
    # real action units: inside the training range [min, max] per dimension (clip_sample)
    assert (a[..., 1] >= -0.5 - 1e-6).all() and (a[..., 1] <= 1 + 1e-6).all()
    wb = window(6, batch=3)
    assert evaluator.sample(wb, n=4, generator=g).shape == (3, 4, 9, 2)
    # past actions may come separately; numpy or torch
    w2 = {k: torch.as_tensor(v) for k, v in w.items() if k != "past_action"}
    assert evaluator.sample(w2, w["past_action"], n=2, generator=g).shape == (2, 9, 2)


def test_sampling_reproducible_with_seed(copilot):
    w = window(4, actions=False)
    a1 = copilot.sample(w, n=5, generator=torch.Generator().manual_seed(42))
    a2 = copilot.sample(w, n=5, generator=torch.Generator().manual_seed(42))
    a3 = copilot.sample(w, n=5, generator=torch.Generator().manual_seed(43))
    assert torch.equal(a1, a2)
    assert not torch.allclose(a1, a3)


def test_batched_sampling_matches_per_window_condition(copilot):
    """Sample b of a batch is conditioned on window b (rows are not mixed up)."""
    wb = window(4, batch=2, actions=False)
    cond = copilot.encode_condition(wb)
    assert cond.shape == (2, 16)
    x = torch.randn(6, 5, 2)
    eps = copilot.predict_noise(cond, x, 10)
    eps0 = copilot.predict_noise(cond[:1], x[:3], 10)
    eps1 = copilot.predict_noise(cond[1:], x[3:], 10)
    assert torch.allclose(eps, torch.cat([eps0, eps1]), atol=1e-5)


def test_normalisation_round_trip(evaluator):
    a = torch.tensor([[-1.0, -0.5], [1.0, 1.0], [0.0, 0.25]])
    x = evaluator.normalize_actions(a)
    assert torch.allclose(x, torch.tensor([[-1.0, -1.0], [1.0, 1.0], [0.0, 0.0]]))
    assert torch.allclose(evaluator.unnormalize_actions(x), a)


def test_save_load_round_trips_samples(tmp_path, evaluator, copilot):
    enc = VisualAutoencoder(EncoderConfig(latent_dim=8))
    evaluator.encoder = enc
    evaluator.train_info = {"steps": 3}
    p = evaluator.save(tmp_path / "ev.pt")
    raw = torch.load(p, weights_only=True)  # plain tensors and config, no pickled classes
    assert raw["format_version"] == 1 and raw["kind"] == "evaluator" and raw["encoder"] is not None
    ev2 = Evaluator.load(p)
    w = window(6)
    s1 = evaluator.sample(w, n=4, generator=torch.Generator().manual_seed(5))
    s2 = ev2.sample(w, n=4, generator=torch.Generator().manual_seed(5))
    assert torch.equal(s1, s2)
    assert ev2.config == evaluator.config and ev2.train_info == {"steps": 3}
    assert torch.equal(ev2.action_min, evaluator.action_min)
    img = np.zeros((96, 96, 3), np.uint8)
    assert torch.equal(ev2.encoder.encode(img[None]), enc.encode(img))
    pc = copilot.save(tmp_path / "co.pt")
    assert isinstance(load_policy(pc), Copilot) and isinstance(load_policy(p), Evaluator)


def test_the_evaluators_per_step_layer_and_checkpoints_from_before_it(tmp_path, copilot):
    assert EvaluatorConfig().obs_step_dim == 32 and CopilotConfig().obs_step_dim == 0
    with pytest.raises(ValueError, match="obs_step_dim must be an integer >= 0, got -1"):
        EvaluatorConfig(obs_step_dim=-1)
    stepped = Evaluator(EvaluatorConfig(t_obs=6, t_pred=9, **SMALL, obs_step_dim=4))
    flat = Evaluator(EvaluatorConfig(t_obs=6, t_pred=9, **SMALL, obs_step_dim=0))
    # each step's 16 features → 4 through one layer shared by the 6 steps, then the MLP over 6 × 4
    assert stepped.obs_encoder.net[0].in_features == 6 * 4 and flat.obs_encoder.net[0].in_features == 6 * 16
    assert stepped.sample(window(6), n=2).shape == (2, 9, 2)
    # a checkpoint whose config has no obs_step_dim was written before the field: a flat window
    p = copilot.save(tmp_path / "co.pt")
    raw = torch.load(p, weights_only=True)
    del raw["config"]["obs_step_dim"]
    save_checkpoint(raw, tmp_path / "old.pt")
    old = Copilot.load(tmp_path / "old.pt")
    assert old.config.obs_step_dim == 0 and old.obs_encoder.step is None
    w = window(4, actions=False)
    g = lambda: torch.Generator().manual_seed(3)  # noqa: E731
    assert torch.equal(old.sample(w, n=2, generator=g()), copilot.sample(w, n=2, generator=g()))


def test_bad_checkpoints_name_the_file(tmp_path, evaluator, copilot):
    p = evaluator.save(tmp_path / "ev.pt")
    with pytest.raises(ValueError, match=r"ev\.pt.*'evaluator'.*expected 'copilot'"):
        Copilot.load(p)
    trunc = tmp_path / "trunc.pt"
    trunc.write_bytes(p.read_bytes()[: p.stat().st_size // 2])
    with pytest.raises(ValueError, match=r"trunc\.pt.*truncated or corrupt"):
        Evaluator.load(trunc)
    payload = torch.load(p, weights_only=True)
    payload["format_version"] = 99
    save_checkpoint(payload, tmp_path / "v99.pt")  # a well-formed file of another version (fresh digest)
    with pytest.raises(ValueError, match=r"v99\.pt.*format version 99"):
        Evaluator.load(tmp_path / "v99.pt")
    enc = VisualAutoencoder(EncoderConfig(latent_dim=8)).save(tmp_path / "enc.pt")
    with pytest.raises(ValueError, match=r"enc\.pt.*'dsafe-visual-encoder'"):
        Evaluator.load(enc)
    with pytest.raises(ValueError, match=r"ev\.pt.*expected 'dsafe-visual-encoder'"):
        VisualAutoencoder.load(p)
    with pytest.raises(FileNotFoundError):
        Evaluator.load(tmp_path / "missing.pt")


def test_save_is_atomic_and_keeps_the_old_file(tmp_path, evaluator, monkeypatch):
    p = evaluator.save(tmp_path / "ev.pt")
    before = p.read_bytes()

    def boom(*a, **k):
        raise KeyboardInterrupt

    monkeypatch.setattr(torch, "save", boom)
    with pytest.raises(KeyboardInterrupt):
        evaluator.save(p)
    assert p.read_bytes() == before
    assert [f.name for f in tmp_path.iterdir()] == ["ev.pt"]  # no temp file left


def test_bad_windows(evaluator):
    w = window(6)
    with pytest.raises(ValueError, match=r"expected \(t_obs=6, 5\).*got \(5, 5\)"):
        evaluator.sample({**w, "state": w["state"][:5]}, n=1)
    with pytest.raises(ValueError, match=r"latent window: expected \(1, 6, 8\), got \(1, 6, 7\)"):
        evaluator.sample({**w, "latent": w["latent"][:, :7]}, n=1)
    with pytest.raises(ValueError, match=r"past_action window: expected \(1, 6, 2\), got \(1, 4, 2\)"):
        evaluator.sample({**w, "past_action": w["past_action"][:4]}, n=1)
    with pytest.raises(ValueError, match="past actions"):
        evaluator.sample({k: v for k, v in w.items() if k != "past_action"}, n=1)
    with pytest.raises(ValueError, match="'latent'"):
        evaluator.sample({k: v for k, v in w.items() if k != "latent"}, n=1)
    bad = {k: v.copy() for k, v in w.items()}
    bad["latent"][2, 3] = np.nan
    with pytest.raises(ValueError, match="latent contains NaN"):
        evaluator.sample(bad, n=1)
    bad = {k: v.copy() for k, v in w.items()}
    bad["state"][0, 0] = np.inf
    with pytest.raises(ValueError, match="state contains NaN"):
        evaluator.encode_condition(bad)
    with pytest.raises(ValueError, match="n must be"):
        evaluator.sample(w, n=0)
    with pytest.raises(ValueError, match="mapping"):
        evaluator.sample(np.zeros((6, 5)), n=1)


def test_ablation_switches_change_the_inputs():
    base = dict(t_obs=3, t_pred=4, **SMALL)
    full = Evaluator(EvaluatorConfig(**base))
    assert full.config.feature_dim == 6 + 8 + 2
    nopos = EvaluatorConfig(**base, use_position=False)
    assert nopos.feature_dim == 4 + 8 + 2
    novis = Evaluator(EvaluatorConfig(**base, use_vision=False))
    assert novis.config.feature_dim == 6 + 2
    assert novis.sample({"state": np.zeros((3, 5)), "past_action": np.zeros((3, 2))}, n=2).shape == (2, 4, 2)
    noact = Evaluator(EvaluatorConfig(**base, use_action_history=False))
    assert noact.sample({"state": np.zeros((3, 5)), "latent": np.zeros((3, 8))}, n=2).shape == (2, 4, 2)
    # without position, moving the car does not change the condition
    m = Evaluator(nopos).eval()
    w = window(3)
    shifted = {**w, "state": w["state"] + np.array([100.0, -50.0, 0, 0, 0], np.float32)}
    assert torch.allclose(m.encode_condition(w), m.encode_condition(shifted))
    assert not torch.allclose(full.encode_condition(w), full.encode_condition(shifted))


def test_state_features_wrap_continuously():
    s = torch.tensor([[1.0, 2.0, np.pi - 1e-4, 3.0, 4.0], [1.0, 2.0, -np.pi + 1e-4, 3.0, 4.0]])
    f = state_features(s)
    assert f.shape == (2, 6) and torch.allclose(f[0], f[1], atol=1e-3)
    assert state_features(s, use_position=False).shape == (2, 4)


def test_image_windows_use_the_embedded_encoder():
    torch.manual_seed(0)
    enc = VisualAutoencoder(EncoderConfig(latent_dim=8)).eval()
    cop = Copilot(CopilotConfig(t_obs=2, t_pred=3, **SMALL), encoder=enc).eval()
    imgs = np.random.default_rng(0).integers(0, 255, size=(2, 96, 96, 3), dtype=np.uint8)
    st = np.zeros((2, 5), np.float32)
    c_img = cop.encode_condition({"state": st, "image": imgs})
    c_lat = cop.encode_condition({"state": st, "latent": enc.encode(imgs)})
    assert torch.allclose(c_img, c_lat, atol=1e-5)


def test_encoder_shapes_and_errors(tmp_path):
    enc = VisualAutoencoder()
    imgs = np.zeros((3, 96, 96, 3), np.uint8)
    z = enc.encode(imgs)
    assert z.shape == (3, 128) and z.dtype == torch.float32
    assert enc.encode(imgs[0]).shape == (1, 128)
    assert enc(torch.zeros(2, 3, 96, 96)).shape == (2, 3, 96, 96)
    with pytest.raises(ValueError, match=r"\(B, 96, 96, 3\).*got \(3, 64, 64, 3\)"):
        enc.encode(np.zeros((3, 64, 64, 3), np.uint8))
    p = enc.save(tmp_path / "e.pt", {"val_mse": 0.1})
    e2 = VisualAutoencoder.load(p)
    assert torch.equal(e2.encode(imgs), z) and e2.train_info == {"val_mse": 0.1}


def test_jit_inference_matches_eager(copilot):
    w = window(4, actions=False)
    eager = copilot.sample(w, n=3, generator=torch.Generator().manual_seed(7))
    copilot.enable_jit()
    traced = copilot.sample(w, n=3, generator=torch.Generator().manual_seed(7))
    assert torch.equal(eager, traced)  # the same kernels: the same numbers, not merely close ones
    assert len(copilot._jit) == 1  # one trace for the one shape, reused at every step
    copilot.enable_jit()  # enabling again keeps the traces
    assert len(copilot._jit) == 1
    cond = copilot.encode_condition(window(4, batch=2, actions=False))
    x = torch.randn(6, 5, 2)
    with torch.no_grad():
        assert torch.allclose(copilot.predict_noise(cond, x, torch.arange(1, 7)),
                              copilot.unet(x, torch.arange(1, 7), cond.repeat_interleave(3, 0)), atol=1e-6)
        # the trace shares the U-Net's parameters: changed weights are used, never a stale copy
        for p in copilot.unet.parameters():
            p.mul_(0.5)
        assert torch.equal(copilot.predict_noise(cond, x, 3), copilot.unet(x, 3, cond.repeat_interleave(3, 0)))
    with torch.enable_grad():  # anything that needs gradients stays eager
        x.requires_grad_(True)
        copilot.predict_noise(cond, x, 3).sum().backward()
        assert x.grad is not None and torch.isfinite(x.grad).all()
    import pickle

    clone = pickle.loads(pickle.dumps(copilot))  # e.g. to a spawned worker: the traces stay behind, jit stays on
    assert clone._jit == {}
    with torch.no_grad():
        assert torch.equal(clone.predict_noise(cond, x, 3), copilot.predict_noise(cond, x, 3))
    copilot.enable_jit(False)
    assert copilot._jit is None


def test_onnx_inference_is_close_to_eager_and_rebuilt_when_enabled_again(copilot, monkeypatch):
    import pickle

    from dsafe_agents.diffusion.unet_onnx import OnnxUnet

    cond = copilot.encode_condition(window(4, batch=2, actions=False))
    x = torch.randn(6, 5, 2, generator=torch.Generator().manual_seed(3))
    with torch.no_grad():
        eager = copilot.unet(x, torch.full((6,), 3), cond.repeat_interleave(3, 0))
        copilot.enable_jit(onnx=True)
        out = copilot.predict_noise(cond, x, 3)
        assert isinstance(next(iter(copilot._jit.values())), OnnxUnet)
        torch.testing.assert_close(out, eager, rtol=1e-4, atol=1e-5)  # close, not to the bit
        for p in copilot.unet.parameters():  # the session holds a copy of the weights made at export
            p.mul_(0.5)
        assert not torch.allclose(copilot.predict_noise(cond, x, 3), copilot.unet(x, 3, cond.repeat_interleave(3, 0)))
        copilot.enable_jit(onnx=True)  # enabling again exports the current weights
        torch.testing.assert_close(copilot.predict_noise(cond, x, 3), copilot.unet(x, 3, cond.repeat_interleave(3, 0)),
                                   rtol=1e-4, atol=1e-5)
        session = next(iter(copilot._jit.values()))
        copilot.predict_noise(cond, x[:2], 3)  # another batch size: the same session
        assert list(copilot._jit.values()) == [session]
        twin = pickle.loads(pickle.dumps(copilot))  # the same weights in another policy: no second export
        twin.enable_jit(onnx=True)
        twin.predict_noise(cond, x, 3)
        assert next(iter(twin._jit.values())) is session
        copilot.enable_jit()  # back to the jit trace: the same numbers as eager mode
        assert torch.equal(copilot.predict_noise(cond, x, 3), copilot.unet(x, 3, cond.repeat_interleave(3, 0)))
    copilot.enable_jit(False)
    monkeypatch.setitem(sys.modules, "onnxruntime", None)  # as if it were not installed
    with pytest.raises(ImportError, match="runtime.backend=jit"):
        copilot.enable_jit(onnx=True)
    with pytest.raises(ValueError, match="runtime.backend must be one of"):
        RuntimeConfig(backend="yes")


def test_onnx_sessions_are_shared_only_by_the_same_weights_and_plan_shape():
    from dsafe_agents.diffusion.unet_onnx import onnx_unet

    torch.manual_seed(0)
    unet = UNetConfig(channels=(8, 16), n_groups=4)
    config = CopilotConfig(t_obs=2, t_pred=8, use_vision=False, num_diffusion_steps=3, cond_dim=16, unet=unet)
    a, b = Copilot(config).unet, Copilot(config).unet
    b.load_state_dict(a.state_dict())  # the same weights; a U-Net's weights do not depend on the plan length

    def example(t_pred, batch=3):
        return torch.zeros(batch, t_pred, 2), torch.ones(batch, dtype=torch.long), torch.zeros(batch, 16)

    assert onnx_unet(a, example(8)) is onnx_unet(b, example(8, batch=5))
    assert onnx_unet(a, example(8)) is not onnx_unet(a, example(12))  # the export fixes the plan length
    assert onnx_unet(a, example(8)) is not onnx_unet(a, example(8), threads=2)
    with torch.no_grad():
        next(b.parameters()).add_(1.0)
    assert onnx_unet(a, example(8)) is not onnx_unet(b, example(8))
