"""Small stand-in models for fast, deterministic tests of guidance, handover and the wrapper."""

from types import SimpleNamespace

import numpy as np
import torch

from dsafe_agents.diffusion.sampler import DDPMSampler
from dsafe_agents.diffusion.schedule import CosineSchedule


class GaussianCopilot:
    """Plans ~ N(mean, s^2 I) in action space; predict_noise is the exact E[eps | x_k] of that distribution."""

    def __init__(self, mean, s=0.05, K=50, t_obs=4):
        self.schedule = CosineSchedule(K)
        self.mean = torch.as_tensor(mean, dtype=torch.float32)
        self.s = s
        self.config = SimpleNamespace(t_obs=t_obs, t_pred=self.mean.shape[0], use_vision=False,
                                      use_action_history=False, clip_sample=False)
        self.encoder = None
        self.calls = 0
        self.fail = None  # set to an exception to inject a model failure

    def encode_condition(self, obs_window, action_window=None):
        if self.fail is not None:
            raise self.fail
        return None

    def predict_noise(self, cond, x, k):
        self.calls += 1
        ab = float(self.schedule.alpha_bars[k])
        return np.sqrt(1 - ab) * (x - np.sqrt(ab) * self.mean) / (ab * self.s**2 + 1 - ab)

    def eps_fn(self, cond):
        return lambda x, k: self.predict_noise(cond, x, k)

    def denoise(self, cond, x_start, k_start, generator=None, guidance=None, *, sampler=None):
        return (sampler or DDPMSampler()).run(self.eps_fn(cond), x_start, k_start, self.schedule,
                                              generator=generator, guidance=guidance)

    def normalize_actions(self, a):
        return torch.as_tensor(a, dtype=torch.float32)

    def unnormalize_actions(self, x):
        return x


class ScriptedEvaluator:
    """Returns ``n`` copies of one constant plan ``[steer, throttle]``; ``steer`` can be changed mid-run."""

    def __init__(self, steer=0.0, throttle=0.3, t_obs=4, t_pred=10):
        self.steer, self.throttle = steer, throttle
        self.config = SimpleNamespace(t_obs=t_obs, t_pred=t_pred, use_vision=False, use_action_history=True)
        self.encoder = None
        self.windows = []
        self.fail = None

    def sample(self, obs_window, action_window=None, n=15, generator=None, *, sampler=None):
        if self.fail is not None:
            raise self.fail
        self.windows.append((obs_window, action_window))
        return torch.tensor([[self.steer, self.throttle]]).expand(n, self.config.t_pred, 2).clone()
