"""Resumable training: a run stopped (crash or signal) and resumed ends bit-identical to one never stopped."""

import os
import random
import re
import signal

os.environ.setdefault("SDL_VIDEODRIVER", "dummy")

import numpy as np
import pytest
import torch

from dsafe_agents.baselines import BehaviorTransformer, BETConfig
from dsafe_agents.copilot import Copilot, CopilotConfig
from dsafe_agents.diffusion import UNetConfig
from dsafe_agents.models import EncoderConfig, VisualAutoencoder
from dsafe_agents.training import (
    EMA,
    TrainCheckpoint,
    TrainConfig,
    TrainingInterrupted,
    WindowTensors,
    train_baseline,
    train_encoder,
    train_policy,
)
from dsafe_agents.training.resume import ResumeError, rng_state, set_rng_state

SMALL_UNET = UNetConfig(channels=(16, 32), n_groups=4, step_embed_dim=16)
CFG = TrainConfig(steps=24, batch_size=16, lr=5e-3, warmup_steps=4, val_every=6, progress=False, keep_best=True)
STOP_AT = 14  # the EMA update (the last part of a step) after which the run dies
EVERY = 5  # steps between saved states


def _windows(n=96, seed=0):
    g = torch.Generator().manual_seed(seed)
    state = torch.randn((n, 3, 5), generator=g)
    fut = torch.stack([torch.tanh(state[:, -1, 2:3]).expand(n, 6), 0.5 * torch.ones(n, 6)], -1)
    fut = fut + 0.02 * torch.randn((n, 6, 2), generator=g)
    return WindowTensors.from_arrays(state=state, future_action=fut, episode=torch.arange(n) // 32)


def _copilot(**kw):
    torch.manual_seed(0)
    return Copilot(CopilotConfig(t_obs=3, t_pred=6, use_vision=False, cond_dim=16, obs_hidden=32, unet=SMALL_UNET,
                                 **kw))


def _same_weights(a: torch.nn.Module, b: torch.nn.Module) -> bool:
    sa, sb = a.state_dict(), b.state_dict()
    return list(sa) == list(sb) and all(torch.equal(sa[k], sb[k]) for k in sa)


@pytest.fixture
def stop_after(monkeypatch):
    """``stop_after(k, action)``: run ``action()`` right after the k-th EMA update (inside step k)."""

    def arm(k, action):
        orig, calls = EMA.update, [0]

        def update(self, model):
            orig(self, model)
            calls[0] += 1
            if calls[0] == k:
                action()

        monkeypatch.setattr(EMA, "update", update)
        return lambda: monkeypatch.setattr(EMA, "update", orig)

    return arm


def _crash():
    raise RuntimeError("simulated crash")


def test_crash_and_resume_ends_on_the_same_weights(tmp_path, stop_after):
    train, val = _windows(), _windows(48, seed=1)
    ref = _copilot()
    h_ref = train_policy(ref, train, val, CFG)  # no checkpoint: the numerics every other run must match
    ck = TrainCheckpoint(tmp_path / "state.pt", every=EVERY)
    disarm = stop_after(STOP_AT, _crash)
    with pytest.raises(RuntimeError, match="simulated crash"):
        train_policy(_copilot(), train, val, CFG, checkpoint=ck)
    disarm()
    saved = torch.load(ck.path, weights_only=True)
    assert saved["step"] == (STOP_AT // EVERY) * EVERY  # the last periodic state; the crashed step is not in it
    resumed = _copilot()
    h = train_policy(resumed, train, val, CFG, checkpoint=ck)
    assert _same_weights(resumed, ref)  # bit-identical, not merely close
    assert h["resumed_at"] == [saved["step"]] and "resumed_at" not in h_ref
    assert h["train_loss"] == h_ref["train_loss"] and h["val_loss"] == h_ref["val_loss"]
    assert (h["best_step"], h["best_val_loss"]) == (h_ref["best_step"], h_ref["best_val_loss"])
    assert torch.load(ck.path, weights_only=True)["step"] == CFG.steps  # the last step is saved too
    again = _copilot()
    train_policy(again, train, val, CFG, checkpoint=ck)  # resuming a finished state only ends it
    assert _same_weights(again, ref)


def test_a_signal_saves_at_the_end_of_its_step(tmp_path, stop_after):
    train, val = _windows(), _windows(48, seed=1)
    ref = _copilot()
    train_policy(ref, train, val, CFG)
    ck = TrainCheckpoint(tmp_path / "state.pt", every=0)  # no periodic saves: only the interrupt's
    handler = signal.getsignal(signal.SIGINT)
    disarm = stop_after(STOP_AT, lambda: os.kill(os.getpid(), signal.SIGTERM))
    with pytest.raises(TrainingInterrupted, match=f"SIGTERM after step {STOP_AT} of {CFG.steps}") as e:
        train_policy(_copilot(), train, val, CFG, checkpoint=ck)
    disarm()
    assert e.value.signum == signal.SIGTERM and e.value.path == ck.path
    assert signal.getsignal(signal.SIGINT) is handler  # the loop's handlers are gone
    assert torch.load(ck.path, weights_only=True)["step"] == STOP_AT
    resumed = _copilot()
    train_policy(resumed, train, val, CFG, checkpoint=ck)
    assert _same_weights(resumed, ref)


def test_checkpointing_does_not_change_an_uninterrupted_run(tmp_path):
    train = _windows()
    cfg = TrainConfig(**{**CFG.__dict__, "keep_best": False})
    ref, saved_often = _copilot(), _copilot()
    train_policy(ref, train, None, cfg)
    train_policy(saved_often, train, None, cfg, checkpoint=TrainCheckpoint(tmp_path / "s.pt", every=1))
    assert _same_weights(saved_often, ref)


def test_encoder_and_baseline_resume(tmp_path, stop_after):
    imgs = np.random.default_rng(0).integers(0, 255, (24, 96, 96, 3), dtype=np.uint8)
    cfg = TrainConfig(steps=12, batch_size=4, warmup_steps=2, val_every=4, progress=False)

    def encoder():
        torch.manual_seed(0)
        return VisualAutoencoder(EncoderConfig(latent_dim=4, channels=(4, 4, 4, 4)))

    ref = encoder()
    h_ref = train_encoder(ref, imgs[:16], imgs[16:], cfg, 5.0)
    ck = TrainCheckpoint(tmp_path / "enc.pt", every=4)
    disarm = stop_after(7, _crash)
    with pytest.raises(RuntimeError):
        train_encoder(encoder(), imgs[:16], imgs[16:], cfg, 5.0, checkpoint=ck)
    disarm()
    resumed = encoder()
    h = train_encoder(resumed, imgs[:16], imgs[16:], cfg, 5.0, checkpoint=ck)
    assert _same_weights(resumed, ref) and h["val_mse"] == h_ref["val_mse"] and h["resumed_at"] == [4]

    def bet():
        torch.manual_seed(0)
        return BehaviorTransformer(BETConfig(role="copilot", t_obs=3, t_pred=6, use_vision=False,
                                             use_action_history=False, num_bins=4))

    train = _windows()
    ref = bet()
    train_baseline(ref, train, None, CFG)
    ck = TrainCheckpoint(tmp_path / "bet.pt", every=EVERY)
    disarm = stop_after(STOP_AT, _crash)
    with pytest.raises(RuntimeError):
        train_baseline(bet(), train, None, CFG, checkpoint=ck)
    disarm()
    resumed = bet()
    train_baseline(resumed, train, None, CFG, checkpoint=ck)
    assert _same_weights(resumed, ref)


def test_a_resume_of_another_run_is_refused_naming_the_field(tmp_path, stop_after):
    train, val = _windows(), _windows(48, seed=1)
    ck = TrainCheckpoint(tmp_path / "state.pt", every=EVERY, run={"data": "a.zarr"})
    disarm = stop_after(STOP_AT, _crash)
    with pytest.raises(RuntimeError):
        train_policy(_copilot(), train, val, CFG, checkpoint=ck)
    disarm()
    cases = [
        ("config.steps", dict(config=TrainConfig(**{**CFG.__dict__, "steps": 50}))),
        ("config.seed", dict(config=TrainConfig(**{**CFG.__dict__, "seed": 1}))),
        ("model.t_pred", dict(policy=lambda: Copilot(CopilotConfig(t_obs=3, t_pred=5, use_vision=False, cond_dim=16,
                                                                    obs_hidden=32, unet=SMALL_UNET)),
                              train=WindowTensors.from_arrays(state=train.tensors["state"],
                                                              future_action=train.tensors["future_action"][:, :5]))),
        ("train_data", dict(train=_windows(seed=2))),
        ("run.data", dict(checkpoint=TrainCheckpoint(ck.path, run={"data": "b.zarr"}))),
    ]
    for field, change in cases:
        policy = change.get("policy", _copilot)()
        with pytest.raises(ResumeError, match=rf"state\.pt: .* another run: {re.escape(field)} is "):
            train_policy(policy, change.get("train", train), val, change.get("config", CFG),
                         checkpoint=change.get("checkpoint", ck))
    ck.path.write_bytes(ck.path.read_bytes()[:1000])  # a damaged state is refused as such
    with pytest.raises(ResumeError, match=r"cannot resume: .*state\.pt: not a readable checkpoint"):
        train_policy(_copilot(), train, val, CFG, checkpoint=ck)
    fresh = _copilot()  # resume=False starts over and replaces the state
    train_policy(fresh, train, val, TrainConfig(**{**CFG.__dict__, "steps": 12}),
                 checkpoint=TrainCheckpoint(ck.path, every=EVERY, run={"data": "a.zarr"}, resume=False))
    assert torch.load(ck.path, weights_only=True)["identity"]["config"]["steps"] == 12
    with pytest.raises(ValueError, match="every must be an integer >= 0"):
        TrainCheckpoint(ck.path, every=-1)


def test_random_states_round_trip():
    g = torch.Generator().manual_seed(3)
    random.seed(1)
    np.random.seed(2)
    torch.manual_seed(4)
    np.random.standard_normal()  # leaves a cached gaussian in numpy's state
    state = rng_state(g)
    first = (random.random(), np.random.standard_normal(3).tolist(), torch.rand(3).tolist(),
             torch.rand(3, generator=g).tolist())
    set_rng_state(state, g)
    assert (random.random(), np.random.standard_normal(3).tolist(), torch.rand(3).tolist(),
            torch.rand(3, generator=g).tolist()) == first


def test_a_second_ctrl_c_stops_at_once():
    from dsafe_agents.training.resume import _deferred_stop

    before = {s: signal.getsignal(s) for s in (signal.SIGINT, signal.SIGTERM)}
    with pytest.raises(KeyboardInterrupt), _deferred_stop(True) as req:
        os.kill(os.getpid(), signal.SIGINT)
        assert req.signum == signal.SIGINT  # the first is only recorded, for the end of the step
        os.kill(os.getpid(), signal.SIGINT)
        pytest.fail("the second SIGINT did not interrupt")
    assert {s: signal.getsignal(s) for s in before} == before
    with _deferred_stop(False) as req:  # inactive: signals untouched
        assert signal.getsignal(signal.SIGINT) is before[signal.SIGINT]
