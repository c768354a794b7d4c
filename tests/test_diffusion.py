"""Cosine schedule, DDPM forward/reverse processes, Tweedie, the U-Net, and multimodality of a tiny model."""

import math
import os

os.environ.setdefault("SDL_VIDEODRIVER", "dummy")

import pytest
import torch

from dsafe_agents.diffusion import (
    ConditionalUnet1D,
    CosineSchedule,
    DDIMSampler,
    DDPMSampler,
    SamplerConfig,
    UNetConfig,
    epsilon_loss,
    posterior_mean,
    q_sample,
    q_step,
    reverse_step,
    tweedie_x0,
)


@pytest.fixture(scope="module")
def sched():
    return CosineSchedule(50)


def test_schedule_monotone_with_cosine_endpoints(sched):
    ab = sched.alpha_bars.double()
    assert sched.K == 50 and ab.shape == (51,)
    assert ab[0] == 1.0
    assert (ab[1:] < ab[:-1]).all()
    assert ab[-1] < 1e-4  # the cosine schedule ends at (almost) pure noise
    s = 0.008
    f = [math.cos((k / 50 + s) / (1 + s) * math.pi / 2) ** 2 for k in range(51)]
    for k in (1, 10, 25, 40):  # away from the clipped last step, ᾱ is the cosine itself
        assert ab[k].item() == pytest.approx(f[k] / f[0], rel=1e-5)
    # ᾱ is the product of the α (Eq. 10's definition) and the Eq. 7 coefficients match their formulas
    assert torch.allclose(torch.cumprod(sched.alphas.double(), 0), ab, atol=1e-6)
    k = torch.arange(1, 51)
    assert torch.allclose(sched.mean_coef[k], 1 / sched.alphas[k].sqrt())
    assert torch.allclose(sched.gammas[k], sched.betas[k] / (1 - sched.alpha_bars[k]).sqrt())
    assert sched.sigmas[1] == 0 and (sched.sigmas[2:] > 0).all()


def test_schedule_bad_config():
    with pytest.raises(ValueError, match="num_steps"):
        CosineSchedule(0)
    with pytest.raises(ValueError, match="k must be in 1..50"):
        posterior_mean(torch.zeros(1, 3, 2), torch.zeros(1, 3, 2), 51, CosineSchedule(50))


def test_closed_form_matches_iterated_forward_process(sched):
    g = torch.Generator().manual_seed(0)
    x0 = torch.tensor([0.7, -0.4]).repeat(40000, 1)
    for k in (1, 5, 20, 50):
        x = x0.clone()
        for j in range(1, k + 1):
            x = q_step(x, j, torch.randn(x.shape, generator=g), sched)
        closed = q_sample(x0, k, torch.randn(x0.shape, generator=g), sched)
        ab = sched.alpha_bars[k]
        for y in (x, closed):  # both are N(√ᾱ x0, (1 − ᾱ) I)
            assert torch.allclose(y.mean(0), ab.sqrt() * x0[0], atol=0.02)
            assert torch.allclose(y.var(0), (1 - ab).expand(2), atol=0.02)
        # without noise, iterating gives exactly the closed-form mean
        z = x0[:1].clone()
        for j in range(1, k + 1):
            z = q_step(z, j, torch.zeros_like(z), sched)
        assert torch.allclose(z, q_sample(x0[:1], k, torch.zeros_like(z), sched), atol=1e-5)


def test_tweedie_recovers_x0_with_true_noise(sched):
    g = torch.Generator().manual_seed(1)
    x0 = torch.rand((8, 15, 2), generator=g) * 2 - 1
    noise = torch.randn(x0.shape, generator=g)
    for k in range(0, 51):
        xk = q_sample(x0, k, noise, sched)
        tol = 1e-5 / max(sched.sqrt_alpha_bars[k].item(), 1e-3) + 1e-5
        assert torch.allclose(tweedie_x0(xk, noise, k, sched), x0, atol=tol), k
    ks = torch.randint(1, 51, (8,), generator=g)  # per-sample steps
    assert torch.allclose(tweedie_x0(q_sample(x0, ks, noise, sched), noise, ks, sched), x0, atol=1e-2)


def test_reverse_step_is_the_ddpm_posterior(sched):
    """With the true noise, Eq. 7's mean equals the posterior mean of q(x^{k-1} | x^k, x^0)."""
    g = torch.Generator().manual_seed(2)
    x0 = torch.randn((4, 6, 2), generator=g)
    noise = torch.randn(x0.shape, generator=g)
    for k in (2, 10, 49):
        xk = q_sample(x0, k, noise, sched)
        ab, abp, b, a = sched.alpha_bars[k], sched.alpha_bars[k - 1], sched.betas[k], sched.alphas[k]
        mu = abp.sqrt() * b / (1 - ab) * x0 + a.sqrt() * (1 - abp) / (1 - ab) * xk
        assert torch.allclose(posterior_mean(xk, noise, k, sched), mu, atol=1e-4)
        z = torch.randn(x0.shape, generator=g)
        assert torch.allclose(reverse_step(xk, noise, k, z, sched), mu + sched.sigmas[k] * z, atol=1e-4)


def test_ddpm_sampler_runs_eq_7_with_guidance_and_a_partial_start(sched):
    x = torch.randn(3, 5, 2)
    assert torch.equal(DDPMSampler().run(lambda x, k: torch.zeros_like(x), x, 0, sched), x)
    seen = []

    def guide(x_k, x0_hat, k):
        seen.append(k)
        return torch.full_like(x_k, 0.1)

    g1, g2 = torch.Generator().manual_seed(3), torch.Generator().manual_seed(3)
    eps = lambda x, k: 0.5 * x  # noqa: E731
    out = DDPMSampler().run(eps, x, 10, sched, generator=g1, guidance=guide)
    assert seen == list(range(10, 0, -1))
    ref = x
    for k in range(10, 0, -1):  # the same chain by hand: guidance enters before the noise (Eq. 12)
        mean = posterior_mean(ref, eps(ref, k), k, sched) + 0.1
        ref = mean + sched.sigmas[k] * torch.randn(ref.shape, generator=g2)
    assert torch.allclose(out, ref, atol=1e-5)
    with pytest.raises(ValueError, match="k_start"):
        DDPMSampler().run(eps, x, 51, sched)


def test_samplers_clamp_the_final_plan_once_and_are_built_from_their_config(sched):
    big = lambda x, k: -10 * torch.ones_like(x)  # noqa: E731  (drives the plan far outside [-1, 1])
    x = torch.zeros(2, 4, 2)
    for sampler in (DDPMSampler(), DDIMSampler(5)):
        assert float(sampler.run(big, x, 20, sched).abs().max()) > 1
        assert float(sampler.run(big, x, 20, sched, clip=True).abs().max()) <= 1
    assert isinstance(SamplerConfig(kind="ddpm", steps=3).build(), DDPMSampler)
    assert SamplerConfig(kind="ddim", steps=3).build() == DDIMSampler(3)
    with pytest.raises(ValueError, match="sampler.kind"):
        SamplerConfig(kind="euler")


def test_epsilon_loss_zero_for_an_oracle(sched):
    g = torch.Generator().manual_seed(4)
    x0 = torch.zeros(16, 4, 2)  # x^k = √(1-ᾱ) ξ, so the oracle ε is x^k / √(1-ᾱ)
    loss = epsilon_loss(lambda xk, k: xk / sched.sqrt_one_minus_alpha_bars[k].view(-1, 1, 1), x0, sched, g)
    assert float(loss) < 1e-10
    assert float(epsilon_loss(lambda xk, k: torch.zeros_like(xk), x0, sched, g)) > 0.5


@pytest.mark.parametrize("horizon", [1, 7, 15, 30])
def test_unet_shapes_any_horizon(horizon):
    net = ConditionalUnet1D(2, 16, UNetConfig(channels=(16, 32, 32), n_groups=4))
    x = torch.randn(5, horizon, 2)
    out = net(x, torch.arange(5), torch.randn(5, 16))
    assert out.shape == (5, horizon, 2) and torch.isfinite(out).all()
    assert net(x, 3, torch.randn(1, 16)).shape == (5, horizon, 2)  # one condition broadcast, int step


def test_unet_uses_condition_and_step():
    torch.manual_seed(0)
    net = ConditionalUnet1D(2, 8, UNetConfig(channels=(16, 32), n_groups=4))
    x, c = torch.randn(2, 15, 2), torch.randn(1, 8)
    base = net(x, 5, c)
    assert not torch.allclose(base, net(x, 5, c + 1.0), atol=1e-4)
    assert not torch.allclose(base, net(x, 40, c), atol=1e-4)
    with pytest.raises(ValueError, match=r"\(B, T, 2\)"):
        net(torch.randn(2, 15, 3), 5, c)
    with pytest.raises(ValueError, match="n_groups"):
        UNetConfig(channels=(30, 64), n_groups=8)
    with pytest.raises(ValueError, match="kernel_size"):
        UNetConfig(kernel_size=4)


def test_tiny_model_learns_both_modes():
    """A tiny policy on a two-mode dataset (same observation, plans at +0.6 or -0.6) samples both modes."""
    from dsafe_agents.copilot import Copilot, CopilotConfig
    from dsafe_agents.training import TrainConfig, WindowTensors, train_policy

    torch.manual_seed(0)
    n, t_obs, t_pred = 512, 2, 8
    mode = torch.arange(n) % 2
    level = torch.where(mode == 1, 0.6, -0.6)
    fut = torch.stack([level[:, None].expand(n, t_pred), torch.zeros(n, t_pred)], dim=-1)
    fut[:4, 0, :] = torch.tensor([1.0, 1.0])  # widen the data range a bit: normalisation is min-max
    fut[4:8, 0, :] = torch.tensor([-1.0, -1.0])
    data = WindowTensors.from_arrays(state=torch.zeros(n, t_obs, 5), future_action=fut)
    cfg = CopilotConfig(
        t_obs=t_obs, t_pred=t_pred, use_vision=False, cond_dim=16, obs_hidden=32,
        unet=UNetConfig(channels=(16, 32), n_groups=4, step_embed_dim=16),
    )
    pol = Copilot(cfg)
    train_policy(pol, data, None, TrainConfig(steps=400, batch_size=128, lr=1e-2, warmup_steps=20,
                                              ema_decay=0.99, progress=False))
    g = torch.Generator().manual_seed(0)
    plans = pol.sample({"state": torch.zeros(t_obs, 5)}, n=200, generator=g)
    steer = plans[:, 1:, 0].mean(1)
    up, down = (steer - 0.6).abs() < 0.2, (steer + 0.6).abs() < 0.2
    assert up.float().mean() > 0.2 and down.float().mean() > 0.2  # both modes are covered
    assert (up | down).float().mean() > 0.8  # and little mass in between (no mode averaging)
