"""The alert: Eq. 4 over the alert's horizon, its hold, the wrapper's report of it, and its drive-level scoring."""

import gymnasium as gym
import numpy as np
import pytest
import torch
from fakes import GaussianCopilot, ScriptedEvaluator

import dsafe_env  # noqa: F401
from dsafe_agents import SharedAutonomyConfig, SharedAutonomyWrapper
from dsafe_agents.alert import AlertConfig, AlertMonitor, failure_forecast
from dsafe_agents.evaluation.alerts import alert_curve, alert_fields, alert_intervals, first_reaching
from dsafe_agents.risk import ReplanContext
from dsafe_agents.surrogate import BicycleModel


class Wall:
    """The safe set x < 10 (V = 10 - x)."""

    def value_torch(self, p):
        return 10.0 - p[..., 0]


class Rail:
    """A car on a rail along x: each step moves it by the plan's longitudinal command."""

    def rollout(self, state, plans, prev=None):
        x = state[0] + plans[..., 1].cumsum(dim=-1)
        return torch.stack([x, torch.zeros_like(x), torch.zeros_like(x)], dim=-1)


CONTEXT = ReplanContext(state=torch.tensor([0.0, 0.0, 0.0, 0.0, 0.0]), certificate=Wall(), dynamics=Rail())


def test_the_failure_probability_is_the_share_of_plans_that_reach_the_boundary_and_when():
    fast = torch.tensor([[0.0, 1.0]]).expand(10, 20, 2)  # reaches x = 10 at the 10th step
    still = torch.zeros(10, 20, 2)
    assert failure_forecast(fast, CONTEXT, horizon=20) == (1.0, pytest.approx(1.0))
    p, ttf = failure_forecast(torch.cat([fast[:3], still[:7]]), CONTEXT, horizon=20)
    assert p == pytest.approx(0.3) and ttf == pytest.approx(1.0)
    assert failure_forecast(still, CONTEXT, horizon=20) == (0.0, None)
    assert failure_forecast(fast, CONTEXT, horizon=9) == (0.0, None)  # the boundary lies past the horizon
    assert failure_forecast(fast, CONTEXT, horizon=20, depth=2.0)[1] == pytest.approx(1.2)  # V <= -2 at x = 12


def test_the_alert_is_raised_after_hold_replans_at_the_level_and_dropped_below_it():
    monitor = AlertMonitor(AlertConfig(level=0.6, hold=2))
    assert monitor.update(0.7, 1.5) is None
    alert = monitor.update(0.8, 1.2)
    assert alert is not None and alert.to_dict() == {"probability": 0.8, "time_to_failure_s": 1.2}
    assert monitor.update(0.5, 1.0) is None and monitor.update(0.9, 1.0) is None  # the run starts over
    monitor.reset()
    assert monitor.alert is None


@pytest.mark.parametrize("field, value", [("level", 0.0), ("level", 1.5), ("hold", 0), ("samples", 2000),
                                          ("horizon", 0), ("depth", -1.0), ("enabled", "yes")])
def test_bad_alert_settings_are_refused_by_name(field, value):
    with pytest.raises(ValueError, match=f"alert.{field}"):
        AlertConfig(**{field: value})


class NoisyEvaluator(ScriptedEvaluator):
    """The scripted plans with a little noise from the generator it is given, as a diffusion model draws."""

    def sample(self, obs_window, action_window=None, n=15, generator=None, *, sampler=None):
        plans = super().sample(obs_window, action_window, n, generator, sampler=sampler)
        return plans + 0.01 * torch.randn(plans.shape, generator=generator)


def _wrapped(evaluator=None, **alert):
    config = SharedAutonomyConfig().override({"trigger.auto": False, **{f"alert.{k}": v for k, v in alert.items()}})
    evaluator = evaluator or ScriptedEvaluator(steer=1.0, throttle=1.0, t_pred=30)
    return SharedAutonomyWrapper(gym.make("DSafeCarRacing-v0"), evaluator,
                                 GaussianCopilot(torch.tensor([[0.0, 0.2]] * 15), s=0.2, K=10), BicycleModel(),
                                 config=config)


def _drive(env, steps=12):
    env.reset(seed=0)
    human = np.array([0.0, 0.3], np.float32)
    return [env.step(human)[4] for _ in range(steps)]


def test_the_wrapper_reports_the_alert_and_it_costs_the_driver_no_control():
    trace = _drive(_wrapped(level=0.5, hold=3, horizon=30, depth=0.0))  # the scripted plans leave the road: p = 1
    alerts = [i["assist"]["alert"] for i in trace]
    assert alerts[:2] == [None, None] and all(a is not None for a in alerts[2:])  # raised on the 3rd replan
    assert alerts[-1]["probability"] == 1.0 and 0 < alerts[-1]["time_to_failure_s"] <= 3.0
    assert all(i["assist"]["alert_probability"] == 1.0 for i in trace)
    assert all(i["assist"]["phase"] == "human" for i in trace)
    np.testing.assert_array_equal([i["executed_action"] for i in trace], np.float32([[0.0, 0.3]] * len(trace)))
    off = _drive(_wrapped(enabled=False))
    assert all(i["assist"]["alert"] is None and i["assist"]["alert_probability"] is None for i in off)


def test_the_alert_draws_from_its_own_stream_so_the_copilot_drives_as_without_it():
    def drive(**alert):
        env = _wrapped(NoisyEvaluator(steer=1.0, throttle=1.0, t_pred=30), **alert)
        env.reset(seed=0)
        out = []
        for t in range(16):
            if t == 4:
                env.request_takeover()
            out.append(env.step(np.array([0.0, 0.3], np.float32))[4])
        return out

    watched, unwatched = drive(level=0.5, horizon=30, depth=0.0), drive(enabled=False)
    assert any(i["assist"]["alert"] for i in watched) and any(i["assist"]["active"] for i in watched)
    np.testing.assert_array_equal([i["executed_action"] for i in watched], [i["executed_action"] for i in unwatched])


def test_alert_intervals_and_the_drive_level_scoring():
    assert alert_intervals([False, True, True, False, True]) == [[1, 3], [4, 5]]
    alone = {"failure_step": 50}
    assisted = {"alerts": [[20, 25], [44, 50]], "takeovers": [45, 60], "failure_step": None, "steps": 100,
                "rho_steps": 10.0}
    f = alert_fields(alone, assisted)
    assert f["alert_lead_s"] == pytest.approx(3.0) and f["emergencies"] == 0 and not f["false_alert"]
    assert f["rho_share"] == pytest.approx(0.1) and not f["prevented_without_takeover"]
    late = alert_fields(alone, {**assisted, "alerts": [[48, 50]], "takeovers": [40]})
    assert late["alert_lead_s"] == pytest.approx(0.2) and late["emergencies"] == 1  # the takeover came first
    fine = alert_fields({"failure_step": None}, {**assisted, "takeovers": []})
    assert fine["false_alert"] and fine["alert_lead_s"] is None


def test_the_alert_curve_replays_the_recorded_probabilities_at_each_level():
    assert first_reaching([0.1, 0.6, 0.7, None, 0.9], 0.5, 2, None) == 2
    assert first_reaching([0.1, 0.6, 0.7, None, 0.9], 0.8, 1, 4) is None  # past the first takeover
    base = {"first_takeover": None}
    records = [
        {**base, "needed": True, "failure_alone": 40, "onset_before_failure_s": 2.0,
         "alert_probability": [0.3] * 20 + [0.9] * 21},  # 0.3 from step 0, 0.9 two seconds ahead
        {**base, "needed": False, "failure_alone": None, "alert_probability": [0.5] * 100},
    ]
    low, mid, high = alert_curve(records, levels=(0.3, 0.6, 0.95))
    assert low["false_alerts"] == 1.0 and low["lead_median_s"] == pytest.approx(4.0)
    assert mid["false_alerts"] == 0.0 and mid["early_alerts"] == 1.0 and mid["lead_median_s"] == pytest.approx(2.0)
    assert high["alerted"] == 0.0 and high["lead_median_s"] is None


def test_the_alerts_table_counts_false_alerts_early_alerts_and_emergencies():
    from dsafe_agents.evaluation.drives import alerts_table

    failing = {"driver": "human:dozing", "needed": True, "takeovers": 2, "emergencies": 1, "alert_lead_s": 1.5,
               "onset_before_failure_s": 1.2, "prevented_without_takeover": False, "rho_share": 0.2}
    fine = {"driver": "human:dozing", "needed": False, "takeovers": 0, "emergencies": 0, "false_alert": True,
            "alert_lead_s": None, "rho_share": 0.0}
    row = next(line for line in alerts_table([failing, fine]).splitlines() if line.startswith("| human:dozing"))
    assert row == "| human:dozing | 1/1 (100 %) | 1/1 (100 %) | 1.5 | 0/1 (0 %) | 1/2 (50 %) | 0.0 % |"


def test_the_calibrated_level_is_the_lowest_within_the_false_alert_budget():
    from dsafe_agents.evaluation.alerts import calibrated_level

    fine = [{"needed": False, "failure_alone": None, "first_takeover": None, "alert_probability": [p]}
            for p in (0.3, 0.5, 0.7, 0.9)]
    assert calibrated_level(fine, false_alert_budget=0.25) == pytest.approx(0.75)  # only the 0.9 drive is alerted
    assert calibrated_level(fine, false_alert_budget=0.0) == pytest.approx(0.95)
    assert calibrated_level([{**fine[0], "alert_probability": [1.0]}], false_alert_budget=0.0) is None
