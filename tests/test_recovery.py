"""Recovery manoeuvres and the recoverability trigger: the last safe moment to intervene."""

import numpy as np
import pytest
import torch
from test_guidance import STATE, straight_road

from dsafe_agents.recovery import held_then_recover, recovery_plans, steps_to_unrecoverable
from dsafe_agents.risk import MarginConfig, ReplanContext, error_margin
from dsafe_agents.surrogate import BicycleModel
from dsafe_agents.trigger import RecoverabilityTrigger, RecoverySettings, Situation, TriggerConfig, recovery_score
from dsafe_env.certificate import SafetyCertificate

MANOEUVRES = recovery_plans(15, (-1.0, -0.5, 0.0, 0.5, 1.0), (-1.0, 0.0))


def margin(clearance: float = 1.0, per_unit: float | None = None) -> MarginConfig:
    """A ``margin`` section of ``clearance`` world units (growing by ``per_unit`` per unit of path)."""
    return MarginConfig(clearance=clearance, per_unit=per_unit, hinge=None, risk=0.0)


def blocked_road(res=0.5):
    """The straight road of ``straight_road`` with a 6 x 8 block across its middle at x = 22..28."""
    xs = np.arange(-30, 210 + res, res)
    ys = np.arange(-30, 30 + res, res)
    road = (np.abs(ys)[:, None] < 5.0) & (xs[None, :] > -20) & (xs[None, :] < 200)
    block = (np.abs(ys)[:, None] < 4.0) & (xs[None, :] > 22) & (xs[None, :] < 28)
    return SafetyCertificate.from_mask(road & ~block, (xs[0], ys[0]), res)


def test_the_manoeuvres_and_the_held_plans_are_laid_out_as_documented():
    assert MANOEUVRES.shape == (10, 15, 2)
    np.testing.assert_allclose(MANOEUVRES[0, 0], [-1.0, -1.0])
    np.testing.assert_allclose(MANOEUVRES[-1, 0], [1.0, 0.0])
    plans = held_then_recover([[0.3, 0.5]], MANOEUVRES, 4)
    assert plans.shape == (1, 5, 10, 19, 2)
    np.testing.assert_allclose(plans[0, 2, 3, :2], [[0.3, 0.5]] * 2)  # held twice,
    np.testing.assert_allclose(plans[0, 2, 3, 2:17], MANOEUVRES[3])  # then the manoeuvre,
    np.testing.assert_allclose(plans[0, 2, 3, 17:], MANOEUVRES[3, -1:].expand(2, 2))  # then its last action


def test_a_car_heading_off_the_road_becomes_unrecoverable_after_a_few_held_steps():
    cert, dyn = straight_road(), BicycleModel()
    states = torch.stack([STATE, torch.tensor([0.0, 0.0, 0.5, 25.0, 0.0]), torch.tensor([0.0, 4.0, 1.2, 25.0, 0.0])])
    held = steps_to_unrecoverable(cert, dyn, states, [[0.0, 0.5]] * 3, MANOEUVRES, max_held=10, margin=margin())
    assert held[0] == -1  # straight down the middle: always recoverable
    assert 1 <= held[1] <= 10  # heading out at 0.5 rad: a few held steps leave no way back
    assert held[2] == 0  # at the edge, pointing out: unrecoverable now
    single = steps_to_unrecoverable(cert, dyn, states[1], [0.0, 0.5], MANOEUVRES, max_held=10, margin=margin())
    assert single.tolist() == [held[1]]  # one situation without the batch axis: the same rule
    braking = recovery_plans(15, (0.0,), (-1.0,))  # only "brake straight": fewer ways out, unrecoverable sooner
    assert steps_to_unrecoverable(cert, dyn, states[1], [0.0, 0.5], braking, max_held=10, margin=margin())[0] <= held[1]


def test_the_recoverability_trigger_fires_within_its_lookahead_and_its_score_decides_the_handback():
    cert, dyn = straight_road(), BicycleModel()
    heading_out = np.array([0.0, 0.0, 0.5, 25.0, 0.0], np.float32)
    held = int(steps_to_unrecoverable(cert, dyn, heading_out, [0.0, 0.5], MANOEUVRES, max_held=10, margin=margin())[0])
    steers, longs = (-1.0, -0.5, 0.0, 0.5, 1.0), (-1.0, 0.0)
    for lookahead, fires in ((held - 1, False), (held, True)):
        recovery = RecoverySettings(lookahead=lookahead, horizon=15, steers=steers, longitudinals=longs,
                                    phased=(), pull_away=None, steer_rate=None)
        trig = TriggerConfig(kind="recoverability", auto=True, recovery=recovery).build(margin())
        assert isinstance(trig, RecoverabilityTrigger) and not trig.needs_intent
        res = trig.assess(Situation(0, ReplanContext(heading_out, cert, dyn), np.array([0.0, 0.5])))
        assert res.fire == fires and res.score == pytest.approx(recovery_score(held, lookahead))
        safe = trig.assess(Situation(1, ReplanContext(STATE.numpy(), cert, dyn), np.array([0.0, 0.5])))
        assert not safe.fire and safe.score == 0.0  # the hand-back reads the same check: recoverable, score 0
    assert recovery_score(-1, 5) == 0.0 and recovery_score(0, 5) == 1.0 and recovery_score(6, 5) == 0.0
    np.testing.assert_allclose(recovery_score(np.array([-1, 0, 3]), 5), [0.0, 1.0, 0.5])


def test_a_margin_that_grows_with_the_path_lets_a_stopped_car_leave_the_edge_and_leaves_a_fast_one_alone():
    cert, dyn = straight_road(), BicycleModel()
    stopped = torch.tensor([0.0, 3.5, 0.6, 0.0, 0.0])  # 1.5 units from the edge, facing it, at a standstill
    go = [0.0, 0.65]  # the driver pulls away
    constant = steps_to_unrecoverable(cert, dyn, stopped, go, MANOEUVRES, max_held=2, margin=margin())[0]
    scaled = steps_to_unrecoverable(cert, dyn, stopped, go, MANOEUVRES, max_held=2, margin=margin(1.0, 0.17))
    assert constant == 2 and scaled[0] == -1  # the constant margin would keep the car braking there for good
    fast = torch.tensor([0.0, 0.0, 0.5, 25.0, 0.0])
    verdicts = [steps_to_unrecoverable(cert, dyn, fast, [0.0, 0.5], MANOEUVRES, max_held=10,
                                       margin=margin(1.0, p))[0] for p in (None, 0.17)]
    assert verdicts[0] == verdicts[1] >= 1  # at speed the rollout covers enough ground for the whole margin


def test_the_error_margin_grows_with_the_path_covered_up_to_the_margin():
    line = torch.stack([torch.arange(1, 11, dtype=torch.float32), torch.zeros(10)], dim=-1)  # 1 unit a step
    m = error_margin(torch.stack([line, 0.2 * line]), torch.zeros(2, 2), 1.5, 0.1)
    np.testing.assert_allclose(m, [[1.0] * 10, [0.2] * 10], rtol=1e-6)  # 10 units of path, then 2
    np.testing.assert_allclose(error_margin(line, torch.zeros(2), 0.5, 0.1), np.full(10, 0.5))  # capped
    np.testing.assert_allclose(error_margin(line, torch.zeros(2), 1.5, None), np.full(10, 1.5))
    with pytest.raises(ValueError, match="margin.per_unit"):
        MarginConfig(per_unit=-0.1)
    np.testing.assert_allclose(margin(1.5, 0.1).along(line, torch.zeros(2)), error_margin(line, torch.zeros(2), 1.5,
                                                                                          0.1))


def test_recovery_settings_are_bounded_by_name():
    for name, value in (("lookahead", -1), ("lookahead", 1000), ("horizon", 0), ("steers", (2.0,)),
                        ("longitudinals", ()), ("pull_away", -1.0), ("substeps", 0)):
        with pytest.raises(ValueError, match=f"trigger.recovery.{name}"):
            RecoverySettings(**{name: value})
    for name, value in (("clearance", -1.0), ("clearance", True), ("hinge", 1000.0), ("risk", "far")):
        with pytest.raises(ValueError, match=f"margin.{name}"):
            MarginConfig(**{name: value})


def test_the_phased_profiles_hold_one_command_for_a_few_steps_then_another():
    plans = recovery_plans(6, (-1.0, 1.0), (-1.0, 0.0), phased=((-0.3, 2, 0.0), (0.3, 4, -1.0)))
    assert plans.shape == (2 * 2 + 2 * 2, 6, 2)  # two held commands and two phased ones, for each steering command
    torch.testing.assert_close(plans[:4], recovery_plans(6, (-1.0, 1.0), (-1.0, 0.0)))
    np.testing.assert_allclose(plans[4, :, 1], [-0.3, -0.3, 0.0, 0.0, 0.0, 0.0])  # slow for a bend, then coast
    np.testing.assert_allclose(plans[7, :, 0], [1.0] * 6)  # the steering is held through both phases
    np.testing.assert_allclose(plans[7, :, 1], [0.3] * 4 + [-1.0] * 2)  # pull away, then stop


def test_a_car_stopped_just_before_an_obstacle_has_no_room_to_drive_on():
    from dsafe_agents.recovery import TURN_RADIUS, room_to_drive_on

    cert = blocked_road()
    before = torch.tensor([[20.0, 0.0, 0.0], [8.0, 0.0, 0.0], [20.0, 0.0, 0.5]])  # 2 and 14 units before the block
    assert room_to_drive_on(cert, before, 0.3, 8.0).tolist() == [False, True, False]
    assert 7.0 < TURN_RADIUS < 8.5  # CarRacing's full-lock turning circle
    assert room_to_drive_on(straight_road(), torch.tensor([[0.0, 0.0, 0.0]]), 0.3, 8.0).tolist() == [True]


def test_a_plan_moves_the_car_when_it_covers_ground_and_a_stopped_car_only_under_throttle():
    from dsafe_agents.recovery import moves
    from dsafe_agents.risk import path_length

    start = torch.zeros(1, 1, 2)
    rolled = torch.tensor([[[0.5, 0.0], [1.0, 0.0], [1.5, 0.0]]] * 2)
    coast, gas = torch.zeros(3, 2), torch.tensor([[0.0, 0.3]] * 3)
    plans = torch.stack([coast, gas])
    rolled_path, still_path = path_length(rolled, start[:, 0]), path_length(torch.zeros(2, 3, 2), start[:, 0])
    assert moves(rolled_path, 10.0, plans).tolist() == [True, True]
    assert moves(rolled_path, 0.0, plans).tolist() == [False, True]  # a stopped car does not roll on coasting
    assert moves(still_path, 10.0, plans).tolist() == [False, False]


def test_a_car_that_could_only_stop_in_front_of_an_obstacle_is_unrecoverable_sooner_when_it_must_drive_on():
    cert, dyn = blocked_road(), BicycleModel()
    family = recovery_plans(15, (-1.0, -0.5, 0.0, 0.5, 1.0), (-1.0, 0.0))
    towards = torch.tensor([-15.0, 0.0, 0.0, 20.0, 0.0])  # 37 units before the block, 20 units/s
    any_way = steps_to_unrecoverable(cert, dyn, towards, [0.0, 0.5], family, max_held=30, margin=margin(0.3))[0]
    stuck = steps_to_unrecoverable(cert, dyn, towards, [0.0, 0.5], family, max_held=30, margin=margin(0.3),
                                   pull_away=8.0)[0]
    assert 0 <= stuck < any_way  # stopping right in front of the block no longer counts as a way out
    middle = steps_to_unrecoverable(straight_road(), dyn, STATE, [0.0, 0.5], family, max_held=10, margin=margin(),
                                    pull_away=8.0)[0]
    assert middle == -1  # down an open road the car can always drive on


def test_the_hand_back_judges_the_humans_command_over_the_release_lookahead():
    cert, dyn = straight_road(), BicycleModel()
    heading_out = np.array([0.0, 0.0, 0.5, 25.0, 0.0], np.float32)
    held = int(steps_to_unrecoverable(cert, dyn, heading_out, [0.0, 0.5], MANOEUVRES, max_held=10, margin=margin())[0])
    steers, longs = (-1.0, -0.5, 0.0, 0.5, 1.0), (-1.0, 0.0)
    recovery = RecoverySettings(lookahead=held - 1, release_lookahead=held + 2, horizon=15, steers=steers,
                                longitudinals=longs, phased=(), pull_away=None, steer_rate=None)
    trig = TriggerConfig(kind="recoverability", auto=True, recovery=recovery).build(margin())
    human = Situation(0, ReplanContext(heading_out, cert, dyn), np.array([0.0, 0.5]))
    assisting = Situation(0, ReplanContext(heading_out, cert, dyn), np.array([0.0, 0.5]), assisting=True)
    assert trig.assess(human).score == 0.0 and not trig.assess(human).fire  # beyond the firing lookahead: calm
    judged = trig.assess(assisting)
    assert not judged.fire and judged.score > 0  # over the longer horizon the command is not safe: not calm yet
    assert judged.score == pytest.approx(recovery_score(held, held + 2))


def test_the_new_recovery_settings_are_bounded_by_name():
    for name, value in (("phased", ((0.3, 101, 0.0),)), ("phased", ((2.0, 3, 0.0),)), ("phased", ((0.3, 3),)),
                        ("pull_away", -1.0), ("pull_away", "far"), ("release_lookahead", -1),
                        ("release_lookahead", 101), ("steer_rate", 0.0), ("steer_rate", 3.0), ("steer_rate", True)):
        with pytest.raises(ValueError, match=f"trigger.recovery.{name}"):
            RecoverySettings(**{name: value})


def test_limit_steering_moves_the_wheel_at_most_the_rate_per_step_and_leaves_free_steps_alone():
    from dsafe_agents.recovery import limit_steering

    plans = torch.tensor([[[1.0, 0.2], [1.0, 0.2], [-1.0, -1.0], [-1.0, -1.0]]])
    limited = limit_steering(plans, -0.5, 0.5)
    torch.testing.assert_close(limited[..., 0], torch.tensor([[0.0, 0.5, 0.0, -0.5]]))
    torch.testing.assert_close(limited[..., 1], plans[..., 1])  # the pedals are untouched
    held = limit_steering(plans, -0.5, 0.5, free=torch.tensor([[True, True, False, False]]))
    torch.testing.assert_close(held[..., 0], torch.tensor([[1.0, 1.0, 0.5, 0.0]]))  # the ramp starts after them
    assert limit_steering(plans, -0.5, None) is plans
    torch.testing.assert_close(limit_steering(plans, 0.0, 2.0), plans)  # a rate of 2 spans the whole range


def test_a_steering_rate_never_makes_a_state_recoverable_for_longer():
    cert, dyn = straight_road(), BicycleModel()
    states = torch.tensor([[0.0, y, th, 20.0, 0.0] for y, th in ((0.0, 0.0), (2.0, 0.3), (-2.0, -0.4), (3.0, 0.5))])
    go = [[0.0, 0.5]] * 4
    prev = [[-1.0, 0.5]] * 4  # the wheels at the opposite lock: a swerve back takes a few steps
    free = steps_to_unrecoverable(cert, dyn, states, go, MANOEUVRES, max_held=10, margin=margin(), prev_actions=prev)
    ramped = steps_to_unrecoverable(cert, dyn, states, go, MANOEUVRES, max_held=10, margin=margin(),
                                    prev_actions=prev, steer_rate=0.5)
    never = lambda h: np.where(h < 0, 99, h)  # noqa: E731
    assert (never(ramped) <= never(free)).all()
    assert (never(ramped) < never(free)).any()  # and on some of them the ramp is the reason it comes sooner
    np.testing.assert_array_equal(steps_to_unrecoverable(cert, dyn, states, go, MANOEUVRES, max_held=10,
                                                         margin=margin(), prev_actions=prev, steer_rate=2.0), free)
