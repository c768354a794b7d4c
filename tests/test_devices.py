"""Device settings: ``auto`` / ``cpu`` / ``cuda``, training on a device, and networks placed apart from the rest."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from dsafe_agents.devices import check_device, resolve_device


@pytest.fixture
def no_gpu(monkeypatch):
    monkeypatch.setattr(torch.cuda, "is_available", lambda: False)


def test_device_settings_are_checked_and_auto_falls_back_to_the_cpu(no_gpu):
    assert resolve_device("auto") == torch.device("cpu") and resolve_device("cpu") == torch.device("cpu")
    assert check_device("cuda:1") == "cuda:1"
    for bad in ("gpu", "cuda:x", "", 3, None):
        with pytest.raises(ValueError, match="must be 'auto', 'cpu', 'cuda' or 'cuda:N'"):
            check_device(bad, "runtime.device")
    with pytest.raises(ValueError, match="'cuda': torch sees no CUDA GPU on this machine"):
        resolve_device("cuda", "train device")


def test_the_device_flags_refuse_a_gpu_that_is_not_there(no_gpu, tmp_path, usage_error):
    from dsafe_agents.training import TrainConfig

    with pytest.raises(ValueError, match="train device must be"):
        TrainConfig(device="gpu")
    assert "torch sees no CUDA GPU" in usage_error(["benchmark", "--device", "cuda", "--out", str(tmp_path / "b")])
    assert "runtime.device must be" in usage_error(["config", "--set", "runtime.device=tpu"])
    assert not (tmp_path / "b").exists()


def test_training_on_the_cpu_device_is_the_default_training():
    from dsafe_agents.evaluator import Evaluator, EvaluatorConfig
    from dsafe_agents.training import TrainConfig, train_policy
    from dsafe_agents.training.data import WindowTensors

    g = torch.Generator().manual_seed(0)
    n, cfg = 64, EvaluatorConfig(t_obs=4, t_pred=8, use_vision=False, num_diffusion_steps=10)
    data = WindowTensors.from_arrays(state=torch.randn(n, 4, 5, generator=g), past_action=torch.rand(n, 4, 2) * 2 - 1,
                                     future_action=torch.rand(n, 8, 2, generator=g) * 2 - 1)
    weights = []
    for device in ("auto", "cpu"):
        torch.manual_seed(0)
        policy = Evaluator(cfg)
        train_policy(policy, data, None, TrainConfig(steps=3, batch_size=16, val_every=0, progress=False,
                                                     device=device))
        weights.append(torch.cat([p.detach().flatten() for p in policy.parameters()]))
        assert policy.train_info["train_config"]["device"] == device
    assert torch.equal(weights[0], weights[1])


def test_placed_networks_get_their_inputs_on_their_device():
    """Networks placed on the meta device (no data) run their forward there: the only error is copying the
    output back, so no input was left on the CPU and the rest of the policy stayed there."""
    from dsafe_agents.loading import load_default_models

    ev, _, _ = load_default_models()
    ev.place_networks("meta")
    assert ev.network_device.type == "meta" and ev.action_min.device.type == "cpu"
    t = ev.config.t_obs
    window = {"state": np.zeros((t, 5), np.float32), "latent": np.zeros((t, ev.config.latent_dim), np.float32),
              "past_action": np.zeros((t, 2), np.float32)}
    for call in (lambda: ev.encode_condition(window), lambda: ev.predict_noise(torch.zeros(1, ev.config.cond_dim),
                                                                               torch.zeros(3, ev.config.t_pred, 2), 5),
                 lambda: ev.encoder.encode(np.zeros((2, 96, 96, 3), np.uint8))):
        with pytest.raises(NotImplementedError, match="Cannot copy out of meta tensor"):
            call()
