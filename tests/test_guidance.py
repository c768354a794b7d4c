"""Risk trigger (Eq. 3-4), safety guidance (Eq. 5, 12) and partial diffusion (Eq. 13, Alg. 1).

Uses an analytic epsilon model (the exact score of a Gaussian plan distribution) so the tests are fast
and deterministic without a trained network.
"""

import numpy as np
import pytest
import torch
from fakes import GaussianCopilot

from dsafe_agents.controller.selection import (
    CertifiedPlan,
    PlanRequest,
    SelectionConfig,
    certified_plan,
    choice_cost,
    escalation_levels,
    shifted,
)
from dsafe_agents.diffusion.sampler import DDIMSampler, DDPMSampler, strided_steps
from dsafe_agents.guidance import GuidanceConfig, SmoothnessTerm, guidance_weight, make_guidance, safety_cost
from dsafe_agents.partial_diffusion import diffusion_step_of_ratio, guided_plan, partial_diffusion
from dsafe_agents.risk import (
    MarginConfig,
    ReplanContext,
    assess_risk,
    certificate_clearance,
    horizon_certificate,
    risk_score,
)
from dsafe_agents.surrogate import BicycleModel
from dsafe_agents.trigger import RiskSettings, Situation, TriggerConfig
from dsafe_env.certificate import SafetyCertificate

PAPER = GuidanceConfig.paper()
NONE = GuidanceConfig.off()


def straight_road(half_width=5.0, res=0.5):
    """Drivable strip |y| < half_width along x in [-20, 200]."""
    xs = np.arange(-30, 210 + res, res)
    ys = np.arange(-30, 30 + res, res)
    mask = (np.abs(ys)[:, None] < half_width) & (xs[None, :] > -20) & (xs[None, :] < 200)
    return SafetyCertificate.from_mask(mask, (xs[0], ys[0]), res)


STATE = torch.tensor([0.0, 0.0, 0.0, 20.0, 0.0])
RIGHT = torch.tensor([[0.6, 0.0]] * 15)
STRAIGHT = torch.tensor([[0.0, 0.0]] * 15)


def request(copilot, state, rho, human, guidance, *, candidates=8, escalate=True, margin=0.0, sampler=None,
            prev_action=None, **kw):
    """A :class:`PlanRequest` on the straight road through the bicycle model: no margin, no hinge, the full DDPM chain
    and 8 candidates unless told otherwise."""
    context = ReplanContext(state, straight_road(), BicycleModel(), prev_action)
    return PlanRequest(copilot, None, context, rho, human, guidance, sampler or DDPMSampler(),
                       SelectionConfig(candidates=candidates, escalate=escalate),
                       MarginConfig(clearance=margin, per_unit=None, hinge=None, risk=0.0), **kw)


def draws(copilot, rho=1.0, human=None, guidance=PAPER, *, n=1, seed=0, sampler=None):
    """``n`` guided draws from ``STATE`` (Eq. 6, :meth:`PlanRequest.draws`)."""
    return request(copilot, STATE, rho, human, guidance, candidates=n, sampler=sampler,
                   generator=torch.Generator().manual_seed(seed)).draws()


def certify(copilot, rho, human=None, guidance=PAPER, prev=None, seed=0, **kw):
    """:func:`certified_plan` of :func:`request` from ``STATE``."""
    return certified_plan(request(copilot, STATE, rho, human, guidance, prev_action=prev,
                                  generator=torch.Generator().manual_seed(seed), **kw))


def test_the_clearance_of_a_plan_is_eq3_less_a_margin_that_grows_with_the_path():
    cert, dyn = straight_road(), BicycleModel()
    plans = torch.cat([STRAIGHT.expand(2, 15, 2), RIGHT.expand(2, 15, 2)])
    r, clear = certificate_clearance(cert, dyn, STATE, plans, margin=1.0)
    torch.testing.assert_close(r, horizon_certificate(cert, dyn, STATE, plans))
    torch.testing.assert_close(clear, r - 1.0)  # a constant margin
    stopped = torch.tensor([0.0, 3.6, 0.0, 0.0, 0.0])  # 1.4 units from the edge, at a standstill
    creep = torch.tensor([[0.0, 0.1]] * 15)[None]  # pulling away gently, along the road
    r, constant = certificate_clearance(cert, dyn, stopped, creep, margin=2.0)
    _, scaled = certificate_clearance(cert, dyn, stopped, creep, margin=2.0, per_unit=0.17)
    assert float(r) > 1.0 and float(constant) < 0 < float(scaled)  # little ground covered: little margin needed


def test_horizon_certificate_and_risk_score_on_hand_made_samples():
    cert, dyn = straight_road(), BicycleModel()
    plans = torch.cat([STRAIGHT.expand(10, 15, 2), RIGHT.expand(5, 15, 2)])
    r = horizon_certificate(cert, dyn, STATE, plans)
    assert torch.all(r[:10] > 0) and torch.all(r[10:] <= 0)
    assert float(r[0]) == pytest.approx(5.0, abs=0.5)  # straight down the middle: min V = half width
    assert risk_score(r) == pytest.approx(5 / 15)
    np.testing.assert_allclose(risk_score(torch.stack([r, -r])), [5 / 15, 10 / 15])  # several replans at once
    a = assess_risk(plans, cert, dyn, STATE)
    assert a.score == pytest.approx(1 / 3) and a.positions.shape == (15, 15, 2)
    situation = Situation(0, ReplanContext(STATE.numpy(), cert, dyn), np.zeros(2), plans)
    for eta, fires in ((0.5, False), (0.3, True)):
        res = TriggerConfig.paper(threshold=eta).build(MarginConfig(risk=0.0)).assess(situation)
        assert res.fire == fires and res.score == pytest.approx(1 / 3)


def test_guidance_weight_schedule():
    assert guidance_weight(50, 50, 0.2) == pytest.approx(0.2)
    assert guidance_weight(25, 50, 0.2) == pytest.approx(0.1)
    assert guidance_weight(0, 50, 0.2) == 0.0


def test_guidance_raises_safety_of_a_plan_that_leaves_the_road():
    cert, dyn = straight_road(), BicycleModel()
    cop = GaussianCopilot(RIGHT, s=0.2)
    res = {}
    for scale in (0.0, 0.2):
        plan = draws(cop, guidance=GuidanceConfig(scale=scale, normalize=False, smoothness=0.0), n=8)
        res[scale] = (safety_cost(cert, dyn, STATE, plan), horizon_certificate(cert, dyn, STATE, plan))
    j0, r0 = res[0.0]
    j1, r1 = res[0.2]
    assert torch.all(r0 <= 0)  # unguided copilot prior drives off the road
    assert torch.all(j1 > j0)
    assert torch.all(r1 > 0)  # guided plans stay on the road


def test_rho_zero_returns_the_human_plan_without_a_model_call():
    cop = GaussianCopilot(RIGHT)
    human = torch.tensor(np.random.default_rng(0).uniform(-1, 1, (30, 2)), dtype=torch.float32)
    out = partial_diffusion(cop, None, 0.0, human_plan=human)
    assert cop.calls == 0
    torch.testing.assert_close(out[0], human[:15])  # the first copilot-horizon actions


@pytest.mark.parametrize("rho, steps", [(0.02, 1), (0.3, 15), (0.5, 25), (1.0, 50)])
def test_noise_to_k_rho_then_denoise_from_k_rho(rho, steps):
    cop = GaussianCopilot(RIGHT)
    assert diffusion_step_of_ratio(rho, 50) == steps
    partial_diffusion(cop, None, rho, human_plan=STRAIGHT, generator=torch.Generator().manual_seed(0))
    assert cop.calls == steps
    cop.calls = 0
    partial_diffusion(cop, None, rho, human_plan=STRAIGHT, sampler=DDIMSampler(10))
    assert cop.calls == min(10, steps)  # the strided chain from k_rho


def test_rho_one_ignores_the_human_plan():
    gen = torch.Generator
    a = partial_diffusion(GaussianCopilot(RIGHT), None, 1.0, human_plan=STRAIGHT, generator=gen().manual_seed(3))
    b = partial_diffusion(GaussianCopilot(RIGHT), None, 1.0, human_plan=-STRAIGHT + 0.5, generator=gen().manual_seed(3))
    torch.testing.assert_close(a, b)


def test_deviation_from_the_human_plan_grows_with_rho():
    human = torch.tensor([[-0.5, 0.4]] * 15)
    devs = []
    for rho in (0.0, 0.2, 0.4, 0.6, 0.8, 1.0):
        cop = GaussianCopilot(RIGHT, s=0.3)
        out = partial_diffusion(cop, None, rho, human_plan=human, generator=torch.Generator().manual_seed(1), n=64)
        devs.append(float((out - human).norm(dim=-1).mean()))
    assert devs[0] == 0.0
    assert all(b > a for a, b in zip(devs, devs[1:], strict=False))
    assert devs[-1] == pytest.approx(float((RIGHT - human).norm(dim=-1).mean()), rel=0.1)  # rho = 1: the copilot mode


def test_non_finite_gradient_is_skipped_and_counted():
    class NaNCertificate:
        def value_torch(self, p):
            return p[..., 0] * float("nan")

    cop = GaussianCopilot(RIGHT)
    g = make_guidance(PAPER, NaNCertificate(), BicycleModel(), STATE, cop.unnormalize_actions, 50)
    out = partial_diffusion(cop, None, 1.0, guidance=g, generator=torch.Generator().manual_seed(0))
    assert torch.isfinite(out).all()
    assert g.skipped_steps == 50


def test_bad_input():
    cop = GaussianCopilot(RIGHT)
    with pytest.raises(ValueError, match="rho"):
        partial_diffusion(cop, None, 1.5, human_plan=STRAIGHT)
    with pytest.raises(ValueError, match="rho"):
        partial_diffusion(cop, None, -0.1, human_plan=STRAIGHT)
    with pytest.raises(ValueError, match="human plan"):
        partial_diffusion(cop, None, 0.5)
    with pytest.raises(ValueError, match="NaN"):
        partial_diffusion(cop, None, 0.5, human_plan=STRAIGHT * float("nan"))
    with pytest.raises(ValueError, match="trigger.risk.samples"):
        RiskSettings(samples=0)
    for eta in (0.0, 1.0, 1.5):
        with pytest.raises(ValueError, match="eta"):
            RiskSettings(threshold=eta)
    with pytest.raises(ValueError, match="state"):
        make_guidance(PAPER, straight_road(), BicycleModel(), [0, float("nan"), 0, 0, 0], cop.unnormalize_actions, 50)
    with pytest.raises(ValueError, match="NaN"):
        horizon_certificate(straight_road(), BicycleModel(), STATE, STRAIGHT * float("nan"))
    with pytest.raises(ValueError, match="NaN"):
        horizon_certificate(straight_road(), BicycleModel(), STATE * float("nan"), STRAIGHT)
    with pytest.raises(ValueError, match="scale"):
        GuidanceConfig(scale=float("inf"))


def test_strided_steps_and_sampler_match_the_target_distribution():
    assert strided_steps(50, 10) == [50, 45, 40, 35, 30, 25, 20, 15, 10, 5, 0]
    assert strided_steps(3, 10) == [3, 2, 1, 0]
    assert strided_steps(0, 10) == [0]
    cop = GaussianCopilot(RIGHT, s=0.3)
    x = torch.randn(4000, 15, 2, generator=torch.Generator().manual_seed(0))
    out = DDIMSampler(10).run(cop.eps_fn(None), x, 50, cop.schedule)
    assert cop.calls == 10
    torch.testing.assert_close(out.mean(0), RIGHT, atol=0.03, rtol=0)
    assert 0.2 < float(out.std(0).mean()) < 0.33  # deterministic DDIM in 10 steps: a little narrower than 0.3


def test_strided_guided_plan_stays_on_the_road():
    cert, dyn = straight_road(), BicycleModel()
    for steps, expect_safe in ((10, True),):
        plan = draws(GaussianCopilot(RIGHT, s=0.2), n=8, sampler=DDIMSampler(steps))
        assert bool(torch.all(horizon_certificate(cert, dyn, STATE, plan) > 0)) == expect_safe


def test_strided_chain_clips_the_first_jump_from_pure_noise():
    cop = GaussianCopilot(RIGHT * 0.5, s=0.3)
    noisy = lambda x, k: cop.predict_noise(None, x, k) * 1.05  # noqa: E731  (a slightly wrong network)
    x = torch.randn(256, 15, 2, generator=torch.Generator().manual_seed(0))
    raw = DDIMSampler(10).run(noisy, x, 50, cop.schedule)
    clipped = DDIMSampler(10).run(noisy, x, 50, cop.schedule, clip=True)
    err = lambda out: float((out.mean(0) - RIGHT * 0.5).abs().max())  # noqa: E731
    assert err(clipped) < 0.1 < err(raw)


def test_risk_horizon_scores_only_the_first_steps():
    cert, dyn = straight_road(), BicycleModel()
    late_turn = torch.cat([STRAIGHT[:10], RIGHT[:10] * 1.6]).expand(15, 20, 2)  # leaves the road after step 10
    assert assess_risk(late_turn, cert, dyn, STATE).score == 1.0
    assert assess_risk(late_turn, cert, dyn, STATE, horizon=8).score == 0.0
    with pytest.raises(ValueError, match="horizon"):
        RiskSettings(horizon=0)


def test_certified_plan_with_one_candidate_is_the_guided_plan():
    cert, dyn, cop = straight_road(), BicycleModel(), GaussianCopilot(RIGHT, s=0.2)
    condition = cop.encode_condition(None)
    guidance = make_guidance(PAPER, cert, dyn, STATE, cop.unnormalize_actions, cop.schedule.K, hinge=None)
    ref = guided_plan(cop, condition, guidance, 0.5, human_plan=STRAIGHT, generator=torch.Generator().manual_seed(4),
                      sampler=DDPMSampler())
    out = certify(cop, 0.5, STRAIGHT, seed=4, candidates=1, escalate=False)
    torch.testing.assert_close(out.plan, ref[0])
    assert out.rho == 0.5 and out.levels_tried == 1


def test_certified_plan_keeps_a_safe_candidate_the_single_sample_misses():
    cert, dyn = straight_road(), BicycleModel()
    cop = GaussianCopilot(torch.tensor([[0.15, 0.0]] * 15), s=0.2)  # about half of its plans leave the road
    singles = torch.stack([
        draws(cop, guidance=NONE, seed=i)[0]
        for i in range(20)])
    single_unsafe = float((horizon_certificate(cert, dyn, STATE, singles) <= 0).float().mean())
    kept = [certify(cop, 1.0, guidance=NONE, seed=i) for i in range(20)]
    assert single_unsafe > 0.4
    assert all(k.safe and k.certificate > 0 for k in kept)
    r = horizon_certificate(cert, dyn, STATE, torch.stack([k.plan for k in kept]))
    torch.testing.assert_close(r, torch.tensor([k.certificate for k in kept]))


def test_certified_plan_escalates_rho_only_when_the_human_plan_is_unsafe():
    cop = GaussianCopilot(STRAIGHT, s=0.3)  # the copilot drives straight down the road
    unsafe_human = certify(cop, 0.1, RIGHT, guidance=NONE)
    assert unsafe_human.safe and unsafe_human.rho > 0.1 and unsafe_human.levels_tried >= 2
    stuck = certify(cop, 0.1, RIGHT, guidance=NONE, escalate=False)
    assert stuck.rho == 0.1 and not stuck.safe and stuck.certificate <= 0
    gentle = torch.tensor([[0.05, 0.0]] * 15)  # safe: kept at the ramp's rho, the candidate closest to it
    kept = certify(cop, 0.3, gentle, guidance=NONE)
    assert kept.rho == 0.3 and kept.safe and kept.levels_tried == 1
    assert escalation_levels(0.3, True) == [0.3, 0.65, 1.0] and escalation_levels(1.0, True) == [1.0]


def test_choice_cost_is_the_mean_distance_to_the_reference():
    ref = torch.zeros(15, 2)
    off_first = torch.zeros(15, 2)
    off_first[:3, 0] = 0.5  # off the reference in the first 3 steps only: mean distance 0.1
    off_later = torch.zeros(15, 2)
    off_later[3:, 0] = 0.2  # on it in the first 3 steps, a little off after them: mean distance 0.16
    plans = torch.stack([off_first, off_later])
    torch.testing.assert_close(choice_cost(plans, ref, 15), torch.tensor([0.1, 0.16]))
    assert choice_cost(plans, None, 15) is None


def _steps(plans: torch.Tensor, prev: torch.Tensor | None = None) -> torch.Tensor:
    """Eq. 15's mean step norm per plan, from ``prev`` when given."""
    a = plans if prev is None else torch.cat([prev.expand(plans.shape[0], 1, 2), plans], dim=1)
    return (a[:, 1:] - a[:, :-1]).norm(dim=-1).mean(dim=-1)


def test_smoothness_guidance_smooths_plans_and_can_continue_the_executed_action():
    cert, dyn = straight_road(), BicycleModel()
    cop = GaussianCopilot(STRAIGHT, s=0.3)  # white plans: every step a jump of about 0.3 per axis
    last = torch.tensor([0.3, 0.5])
    rough, smooth = [], []
    for mu, out in ((0.0, rough), (0.15, smooth)):
        cfg = GuidanceConfig(scale=0.0, smoothness=mu)
        for i in range(6):
            out.append(certify(cop, 1.0, guidance=cfg, prev=last, seed=i, candidates=4).plan)
    rough, smooth = torch.stack(rough), torch.stack(smooth)
    assert float(_steps(smooth).mean()) < 0.5 * float(_steps(rough).mean())
    g = make_guidance(GuidanceConfig(scale=0.0, smoothness=0.1), cert, dyn, STATE, cop.unnormalize_actions, 50,
                      continue_from=last)
    x = torch.randn(3, 15, 2, generator=torch.Generator().manual_seed(0))
    stepped = x + g(x, x, 10)  # one guidance step lowers the squared steps, the first one from `last` included
    assert bool(torch.all(_steps(stepped, last) < _steps(x, last)))
    assert not torch.any(make_guidance(NONE, cert, dyn, STATE, cop.unnormalize_actions, 50)(x, x, 10))
    for bad in (-0.1, 0.2, float("nan")):
        with pytest.raises(ValueError, match="smoothness"):
            GuidanceConfig(smoothness=bad)


def test_the_pace_term_pushes_a_slow_copilot_to_more_gas_and_leaves_a_human_plan_alone():
    cert, dyn = straight_road(), BicycleModel()
    cop = GaussianCopilot(STRAIGHT, s=0.3)  # a copilot that coasts
    slow = torch.tensor([0.0, 0.0, 0.0, 5.0, 0.0])
    paced = GuidanceConfig(scale=0.0, smoothness=0.0, pace=0.2, pace_speed=20.0)
    x = torch.zeros(2, 15, 2)
    step = make_guidance(paced, cert, dyn, slow, cop.unnormalize_actions, 50)(x, x, 25)
    torch.testing.assert_close(step[..., 1], torch.full((2, 15), 0.2 * (1 - 5 / 20) * 25 / 50))
    assert not torch.any(step[..., 0])  # the steering is left alone
    assert not torch.any(make_guidance(paced, cert, dyn, STATE * 2, cop.unnormalize_actions, 50)(x, x, 25))  # fast

    def plan(rho, guidance, human=None):
        return certified_plan(request(cop, slow, rho, human, guidance, candidates=4,
                                      generator=torch.Generator().manual_seed(0)))
    off = GuidanceConfig(scale=0.0, smoothness=0.0, pace=0.0)
    assert float(plan(1.0, paced).plan[:, 1].mean()) > float(plan(1.0, off).plan[:, 1].mean()) + 0.1
    torch.testing.assert_close(plan(0.5, paced, STRAIGHT).plan, plan(0.5, off, STRAIGHT).plan)
    for name, bad in (("pace", -0.1), ("pace_speed", 0.0)):
        with pytest.raises(ValueError, match=f"guidance.{name}"):
            GuidanceConfig(**{name: bad})


def test_guidance_is_the_sum_of_its_terms():
    cert, dyn = straight_road(), BicycleModel()
    unnorm = GaussianCopilot(STRAIGHT).unnormalize_actions
    x = torch.randn(2, 15, 2, generator=torch.Generator().manual_seed(1))
    both = make_guidance(GuidanceConfig(scale=0.2, smoothness=0.1, pace=0.0), cert, dyn, STATE, unnorm, 50)
    safety = make_guidance(GuidanceConfig(scale=0.2, smoothness=0.0, pace=0.0), cert, dyn, STATE, unnorm, 50)
    smooth = make_guidance(GuidanceConfig(scale=0.0, smoothness=0.1, pace=0.0), cert, dyn, STATE, unnorm, 50)
    torch.testing.assert_close(both(x, x, 25), safety(x, x, 25) + smooth(x, x, 25))
    torch.testing.assert_close(both.without(SmoothnessTerm)(x, x, 25), safety(x, x, 25))
    paced = make_guidance(GuidanceConfig(scale=0.2, smoothness=0.1, pace=0.1, pace_speed=30.0), cert, dyn, STATE,
                          unnorm, 50)
    pace = make_guidance(GuidanceConfig(scale=0.0, smoothness=0.0, pace=0.1, pace_speed=30.0), cert, dyn, STATE,
                         unnorm, 50)
    torch.testing.assert_close(paced(x, x, 25), both(x, x, 25) + pace(x, x, 25))


def test_certified_plan_brakes_unsmoothed_when_no_smooth_plan_is_safe(monkeypatch):
    import dsafe_agents.controller.selection as selection

    cop = GaussianCopilot(STRAIGHT, s=0.3)
    seen = []
    real = selection.guided_plan

    def spy(copilot, cond, guidance, level, **kw):
        seen.append((level, any(isinstance(t, SmoothnessTerm) for t in guidance.terms)))
        return real(copilot, cond, guidance, level, **kw)

    monkeypatch.setattr(selection, "guided_plan", spy)
    cfg = GuidanceConfig(scale=0.0, smoothness=0.1)
    kept = certify(cop, 0.3, STRAIGHT, guidance=cfg)
    assert kept.safe and seen == [(0.3, True)]  # a safe smooth plan: no other level is sampled
    seen.clear()
    never = certify(cop, 0.3, RIGHT, guidance=cfg, margin=100.0)  # nothing passes: every level, then unsmoothed
    assert seen == [(0.3, True), (0.65, True), (1.0, True), (1.0, False)] and never.levels_tried == 4
    assert not never.safe
    seen.clear()
    certify(cop, 0.3, RIGHT, guidance=cfg, margin=100.0, escalate=False)  # the emergency level keeps the ramp's ρ
    assert seen == [(0.3, True), (0.3, False)]


def test_a_plan_that_keeps_the_car_going_is_kept_before_one_that_only_passes_by_stopping():
    from dsafe_agents.recovery import recovery_plans

    brake = GaussianCopilot(torch.tensor([[0.0, -1.0]] * 15), s=0.05)  # a copilot that keeps the car standing
    stopped = torch.tensor([0.0, 0.0, 0.0, 0.0, 0.0])
    family = recovery_plans(15, (0.0,), (-1.0,), phased=((0.6, 6, -1.0),))  # stand still; pull away, then stop

    def plan(**kw):
        return certified_plan(request(brake, stopped, 1.0, None, PAPER, candidates=4, recoveries=family,
                                      generator=torch.Generator().manual_seed(0), **kw))
    stays = plan()
    assert stays.safe and not stays.recovery  # no preference: the copilot's safe stand-still
    goes = plan(pull_away=8.0)
    assert goes.safe and goes.recovery and float(goes.plan[0, 1]) == pytest.approx(0.6)  # pulls away
    stuck = plan(pull_away=500.0)  # no arc that long is clear anywhere: nothing keeps the car going
    assert stuck.safe and not stuck.recovery  # the copilot's own stop comes before a manoeuvre's


def test_when_only_stopping_is_safe_the_kept_manoeuvre_keeps_the_steering_the_car_already_has():
    from dsafe_agents.recovery import recovery_plans

    swerve = GaussianCopilot(torch.tensor([[1.0, 1.0]] * 15), s=0.05)  # full lock at full throttle: off the road
    family = recovery_plans(15, (-1.0, 0.0, 1.0), (-1.0,))  # brake, wheels held left, straight or right
    slow = torch.tensor([0.0, 0.0, 0.0, 3.0, 0.0])

    def kept(prev):
        return certified_plan(request(swerve, slow, 1.0, None, PAPER, candidates=4, recoveries=family,
                                      pull_away=8.0, prev_action=prev, generator=torch.Generator().manual_seed(0)))
    for steer in (-1.0, 1.0):
        plan = kept(np.array([steer, 0.0]))
        assert plan.safe and plan.recovery and float(plan.plan[0, 1]) == -1.0  # it stops
        assert float(plan.plan[0, 0]) == steer  # without swinging the wheels to the other lock


def test_a_kept_plan_shifted_keeps_its_remaining_actions_and_repeats_its_last():
    plan = torch.arange(10.0).reshape(5, 2)
    kept = CertifiedPlan(plan, 0.65, 1.5, True, 2, recovery=True)
    tail = shifted(kept, 2)
    torch.testing.assert_close(tail.plan, torch.tensor([[4.0, 5.0], [6.0, 7.0], [8.0, 9.0], [8.0, 9.0], [8.0, 9.0]]))
    assert (tail.rho, tail.recovery) == (0.65, True)
    torch.testing.assert_close(shifted(kept, 0).plan, plan)
    torch.testing.assert_close(shifted(kept, 99).plan, plan[-1:].expand(5, 2))  # at most its last action


def test_when_no_fresh_plan_keeps_the_car_going_the_last_replans_plan_is_driven_on_while_it_passes():
    from dsafe_agents.recovery import recovery_plans

    swerve = GaussianCopilot(torch.tensor([[1.0, 1.0]] * 15), s=0.05)  # full lock at full throttle: off the road
    family = recovery_plans(15, (0.0,), (-1.0,))  # the floor: brake straight, which stops the car
    moving = torch.tensor([0.0, 0.0, 0.0, 10.0, 0.0])
    coast = CertifiedPlan(torch.tensor([[0.0, 0.0]] * 15), 1.0, 4.0, True, 1)  # certified one replan ago
    off_road = CertifiedPlan(torch.tensor([[1.0, 1.0]] * 15), 1.0, 4.0, True, 1)

    def kept(previous):
        return certified_plan(request(swerve, moving, 1.0, None, PAPER, candidates=4, recoveries=family,
                                      pull_away=8.0, previous=previous, generator=torch.Generator().manual_seed(0)))
    stops = kept(None)
    assert stops.recovery and float(stops.plan[0, 1]) == -1.0  # no backup: the manoeuvre brakes
    goes = kept(coast)
    assert goes.safe and not goes.recovery and goes.certificate > 0
    torch.testing.assert_close(goes.plan, coast.plan)  # the backup still passes and keeps the car going
    assert kept(off_road).recovery  # a backup that no longer passes is not kept


def test_with_a_steering_rate_every_kept_plan_turns_the_wheel_gradually_from_the_last_command():
    from dsafe_agents.recovery import recovery_plans

    flick = GaussianCopilot(torch.tensor([[0.6, 0.0]] * 2 + [[0.0, 0.0]] * 13), s=0.02)  # a flick right, then straight
    family = recovery_plans(15, (-1.0, 0.0, 1.0), (-1.0, 0.0))
    prev = np.array([-0.8, 0.0])  # the wheels are near left lock
    slow = torch.tensor([0.0, 0.0, 0.0, 5.0, 0.0])
    free = certified_plan(request(flick, slow, 1.0, None, PAPER, candidates=4, recoveries=family, prev_action=prev,
                                  generator=torch.Generator().manual_seed(0)))
    assert not free.recovery and abs(float(free.plan[0, 0]) - prev[0]) > 1.0  # as drawn: a jump of 1.4
    kept = certified_plan(request(flick, slow, 1.0, None, PAPER, candidates=4, recoveries=family, prev_action=prev,
                                  steer_rate=0.5, generator=torch.Generator().manual_seed(0)))
    steer = np.concatenate([[prev[0]], kept.plan[:, 0].numpy()])
    assert kept.safe and not kept.recovery and np.abs(np.diff(steer)).max() <= 0.5 + 1e-6
    assert float(kept.plan[0, 0]) == pytest.approx(-0.3, abs=1e-6)  # towards the copilot's flick, by the rate
