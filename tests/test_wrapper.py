"""SharedAutonomyWrapper: phases and the rho ramp, methods, fallback, reproducibility, checkers, bad input."""

import re
import warnings

import gymnasium as gym
import numpy as np
import pytest
import torch
from fakes import GaussianCopilot, ScriptedEvaluator
from gymnasium.utils.env_checker import check_env
from stable_baselines3.common.env_checker import check_env as sb3_check_env

import dsafe_env  # noqa: F401
from dsafe_agents import SharedAutonomyConfig, SharedAutonomyWrapper
from dsafe_agents.surrogate import BicycleModel

STRAIGHT_PLAN = torch.tensor([[0.0, 0.2]] * 15)


PINNED = {
    "authority.release_time": 1.0,
    # the scripted plans leave the road within 15 steps, and the held-command check would see the scripted
    # human's own command: these tests pin the trigger they are built on (the paper's risk trigger)
    "trigger.kind": "risk",
    "selection.recovery": False,
    "trigger.risk.horizon": 15,
    "margin.risk": 0.0,
    "trigger.risk.inaction": False,
    "t_exec": 2,  # the step indices below assume a replan every 2 steps over a 4-replan ramp
    "authority.ramp_replans": 4,
    "sampler.kind": "ddpm",  # the fakes' exact noise prediction: the full chain
    "alert.enabled": False,  # its samples would change what the tests count (tests/test_alert.py)
}


def wrapped(method="diffusion_safe", evaluator=None, copilot=None, **overrides):
    """A wrapper around the fakes; ``overrides`` by dotted name, ``__`` for the dot (``trigger__risk__samples=5``)."""
    dotted = {k.replace("__", "."): v for k, v in overrides.items()}
    config = SharedAutonomyConfig().override({**PINNED, "method": method, **dotted})
    return SharedAutonomyWrapper(
        gym.make("DSafeCarRacing-v0"),
        evaluator or ScriptedEvaluator(steer=1.0, throttle=1.0, t_pred=30),
        copilot or GaussianCopilot(STRAIGHT_PLAN, s=0.2, K=10),
        BicycleModel(),
        config=config,
    )


def run(env, steps, human=(0.0, 0.3), seed=0, on_step=None):
    obs, info = env.reset(seed=seed)
    trace = []
    for t in range(steps):
        if on_step:
            on_step(t, env)
        obs, r, term, trunc, info = env.step(np.array(human, np.float32))
        trace.append(info)
        if term or trunc:
            break
    return trace


def test_rho_ramp_and_phases_follow_the_config():
    ev = ScriptedEvaluator(steer=1.0, throttle=1.0, t_pred=30)  # every intent plan leaves the road: risk 1

    def calm_down(t, env):
        if t == 8:
            ev.steer, ev.throttle = 0.0, -1.0  # from now on the human brakes straight: safe
            ev.config.t_pred = 2  # (a two-step plan cannot leave the road from on it)

    brake = GaussianCopilot(torch.tensor([[0.0, -1.0]] * 15), s=0.05, K=10)  # the car stays at the start
    trace = run(wrapped(evaluator=ev, copilot=brake, authority__rho_min=0.3), 30, on_step=calm_down)
    phases = [i["assist"]["phase"] for i in trace]
    rhos = [round(i["assist"]["rho"], 3) for i in trace]
    assert trace[0]["assist"]["triggered"] and trace[0]["assist"]["risk"] == 1.0
    assert not any(i["assist"]["triggered"] for i in trace[1:])
    assert rhos[:8] == [0.3, 0.3, 0.533, 0.533, 0.767, 0.767, 1.0, 1.0]
    assert phases[:8] == ["handover"] * 6 + ["copilot"] * 2
    # calm from the replan at step 8: 1.0 s = 10 steps later (step 16) the hand-back ramp starts
    assert phases[8:16] == ["copilot"] * 8
    assert phases[16:22] == ["handback"] * 6 and rhos[16:22] == [0.767, 0.767, 0.533, 0.533, 0.3, 0.3]
    assert phases[22:] == ["human"] * len(phases[22:])


def test_hard_switch_jumps_and_instant_handback():
    trace = run(wrapped("hard_switch"), 6)
    assert trace[0]["assist"]["phase"] == "copilot" and trace[0]["assist"]["rho"] == 1.0


def test_human_only_executes_the_human_action_and_still_scores_risk():
    trace = run(wrapped("human_only"), 12, human=(0.25, 0.4))
    for info in trace:
        np.testing.assert_array_equal(info["executed_action"], np.array([0.25, 0.4], np.float32))
        assert not info["assist"]["active"]
    assert trace[0]["assist"]["risk"] == 1.0 and trace[0]["assist"]["triggered"]


def test_diffusion_safe_never_mixes_and_simple_blend_does():
    safe = run(wrapped("diffusion_safe"), 10, human=(-0.5, 0.5))
    for info in safe:
        plan = info["assist"]["plan"]
        assert np.any(np.all(np.isclose(plan, info["executed_action"], atol=1e-6), axis=1))
    blend = run(wrapped("simple_blend"), 10, human=(-0.5, 0.5))
    first = blend[0]
    k = 1.0 - first["assist"]["rho"]
    a_h, a_c = first["human_action"], first["assist"]["plan"][0]
    np.testing.assert_allclose(first["executed_action"], np.clip(k * a_h + (1 - k) * a_c, -1, 1), atol=1e-6)
    assert not np.allclose(first["executed_action"], a_h) and not np.allclose(first["executed_action"], a_c)


def test_copilot_failure_falls_back_and_never_emits_a_bad_action():
    cp = GaussianCopilot(STRAIGHT_PLAN, s=0.2, K=10)

    def break_copilot(t, env):
        if t == 4:
            cp.fail = RuntimeError("injected failure")

    trace = run(wrapped(copilot=cp), 22, on_step=break_copilot)
    assert trace[4]["assist"]["fallback"] and "injected failure" in trace[4]["assist"]["fallback"]
    for info in trace:
        a = info["executed_action"]
        assert np.all(np.isfinite(a)) and np.all(np.abs(a) <= 1)
    # the last finite plan (made at step 2, 15 actions) is continued to its end, then the car brakes straight
    assert all("continuing" in i["assist"]["fallback"] for i in trace[5:17] if i["assist"]["fallback"])
    assert all("braking straight" in i["assist"]["fallback"] for i in trace[17:])
    np.testing.assert_array_equal(trace[-1]["executed_action"], [0.0, -1.0])


def test_non_finite_plan_and_evaluator_failure_are_survived():
    nan_cp = GaussianCopilot(STRAIGHT_PLAN * float("nan"), K=10)
    trace = run(wrapped(copilot=nan_cp), 4)
    assert "non-finite" in trace[0]["assist"]["fallback"]
    np.testing.assert_array_equal(trace[0]["executed_action"], [0.0, -1.0])
    ev = ScriptedEvaluator(t_pred=30)
    ev.fail = ValueError("evaluator down")
    trace = run(wrapped(evaluator=ev), 4, human=(0.1, 0.2))
    assert "evaluator down" in trace[0]["assist"]["fallback"]
    np.testing.assert_allclose(trace[0]["executed_action"], [0.1, 0.2])  # no trigger on a failure


def test_reproducible_with_a_seed():
    a = run(wrapped(), 10, seed=5)
    b = run(wrapped(), 10, seed=5)
    for x, y in zip(a, b, strict=True):
        np.testing.assert_array_equal(x["executed_action"], y["executed_action"])
        np.testing.assert_array_equal(x["assist"]["plan"], y["assist"]["plan"])


def test_windows_hold_the_observation_history_and_past_human_actions():
    ev = ScriptedEvaluator(steer=0.0, throttle=0.0, t_obs=4, t_pred=30)
    env = wrapped(evaluator=ev, t_exec=1)
    obs, _ = env.reset(seed=0)
    states = [obs["state"]]
    for t in range(6):
        obs, *_ = env.step(np.array([0.1 * t, 0.2], np.float32))
        states.append(obs["state"])
    w, acts = ev.windows[-1]  # the replan at step 5 saw s_2..s_5 and a_1..a_4
    np.testing.assert_allclose(w["state"], np.stack(states[2:6]))
    np.testing.assert_allclose(acts[:, 0], [0.1, 0.2, 0.3, 0.4], atol=1e-6)
    w0, a0 = ev.windows[0]  # at reset: padded with the first frame / first action
    np.testing.assert_allclose(w0["state"], np.stack([states[0]] * 4))
    np.testing.assert_allclose(a0, np.zeros((4, 2)) + [0.0, 0.2])


def test_bad_human_action_is_refused_before_anything_is_applied():
    env = wrapped()
    env.reset(seed=0)
    before = env.unwrapped.car_state()
    with pytest.raises(ValueError, match="finite"):
        env.step(np.array([np.nan, 0.0]))
    with pytest.raises(ValueError, match="shape"):
        env.step(np.zeros(3))
    np.testing.assert_array_equal(env.unwrapped.car_state(), before)
    with pytest.raises(RuntimeError, match="reset"):
        wrapped().step(np.zeros(2))


@pytest.mark.parametrize("kind", ["risk", "recoverability"])
def test_the_human_plan_comes_from_intent_samples_unless_the_trigger_draws_its_own(kind):
    ev = ScriptedEvaluator(steer=1.0, throttle=1.0, t_pred=30)
    drawn = []
    sample = ev.sample
    ev.sample = lambda *a, n=15, **kw: drawn.append(n) or sample(*a, n=n, **kw)
    env = wrapped(evaluator=ev, trigger__kind=kind, trigger__risk__samples=9, selection__intent_samples=3)
    trace = run(env, 12, on_step=lambda t, e: e.request_takeover() if t == 0 else None)
    handing_over = [i for i in trace if i["assist"]["phase"] == "handover"]
    assert handing_over and all(i["assist"]["human_plan"] is not None for i in handing_over)
    assert set(drawn) == ({9} if kind == "risk" else {3})  # the risk trigger's samples serve the handover too


def test_config_validation_names_the_field_its_value_and_the_range():
    for name, value in [("method", "blend"), ("authority.rho_min", 1.5), ("t_exec", 0), ("trigger.risk.threshold", 1.0),
                        ("trigger.risk.samples", 0), ("trigger.risk.samples", 10**7), ("authority.handback", "slow"),
                        ("authority.release_time", 0), ("margin.clearance", -1.0), ("selection.anchor_fade", 0),
                        ("selection.anchor_fade", 2.5), ("sampler.steps", 10**6), ("trigger.risk.horizon", 10**6),
                        ("selection.candidates", 0), ("seed", -1), ("runtime.backend", "no"),
                        ("selection.candidates", 0), ("selection.intent_samples", 0), ("margin.per_unit", -1)]:
        with pytest.raises(ValueError, match=re.escape(name) + ".*got"):
            SharedAutonomyConfig().override({name: value})


def test_one_nested_field_has_the_same_name_in_python_and_on_the_command_line():
    from dsafe_agents.cli import build_parser
    from dsafe_agents.commands._common import resolve_config

    py = SharedAutonomyConfig().override({"trigger.risk.threshold": 0.55})
    args = build_parser().parse_args(["config", "--set", "trigger.risk.threshold=0.55"])
    assert resolve_config(args, "config") == py and py.trigger.risk.threshold == 0.55
    assert py.authority == SharedAutonomyConfig().authority  # the rest is the shipped tree


def test_the_wrapper_runs_its_models_through_jit_traces_unless_told_not_to(tiny_models):
    ev, cp = tiny_models(8, 6, steps=4)
    settings = {"trigger.risk.threshold": 0.01, "trigger.risk.horizon": None}
    env = SharedAutonomyWrapper(gym.make("DSafeCarRacing-v0"), ev, cp, BicycleModel(),
                                config=SharedAutonomyConfig().override({**settings, "runtime.backend": "jit"}))
    # traced at construction for the shapes the replans use: the evaluator's samples for the human plan (the shipped
    # trigger draws none itself) and for the alert, the copilot's candidates
    intents = {SharedAutonomyConfig().selection.intent_samples, SharedAutonomyConfig().alert.samples}
    assert {key[0][0] for key in ev._jit} == intents and [key[0][0] for key in cp._jit] == [8]
    takeover = lambda t, e: t == 1 and e.request_takeover()  # noqa: E731
    traced = run(env, 6, seed=3, on_step=takeover)
    assert len(ev._jit) == len(intents) and len(cp._jit) == 1  # the replans used those traces, no other shape
    env = SharedAutonomyWrapper(gym.make("DSafeCarRacing-v0"), ev, cp, BicycleModel(),
                                config=SharedAutonomyConfig().override({**settings, "runtime.backend": "eager"}))
    assert ev._jit is None and cp._jit is None
    eager = run(env, 6, seed=3, on_step=takeover)
    assert [i["executed_action"].tolist() for i in traced] == [i["executed_action"].tolist() for i in eager]
    # the shipped runtime: one onnxruntime session per model, for every batch size
    env = SharedAutonomyWrapper(gym.make("DSafeCarRacing-v0"), ev, cp, BicycleModel(),
                                config=SharedAutonomyConfig().override(settings))
    assert SharedAutonomyConfig().runtime.backend == "onnx"
    assert list(ev._jit) == list(cp._jit) == [("onnx", torch.float32)]
    shipped = run(env, 6, seed=3, on_step=takeover)
    assert [i["assist"]["active"] for i in shipped] == [i["assist"]["active"] for i in eager]
    assert list(ev._jit) == list(cp._jit) == [("onnx", torch.float32)]


def test_wrapped_env_passes_the_checkers_with_real_models(tiny_models):
    ev, cp = tiny_models(8, 6, steps=4)
    make = lambda: SharedAutonomyWrapper(gym.make("DSafeCarRacing-v0"), ev, cp, BicycleModel())  # noqa: E731
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        warnings.filterwarnings("ignore", category=DeprecationWarning)
        warnings.filterwarnings("ignore", message=".*different from the unwrapped.*")
        check_env(make(), skip_render_check=True)
        sb3_check_env(make(), warn=True)


def test_missing_default_models_explain_how_to_pass_them(monkeypatch, tmp_path):
    import dsafe_agents.loading as p

    monkeypatch.setattr(p, "DEFAULTS_DIR", tmp_path)
    with pytest.raises(FileNotFoundError, match="evaluator=Evaluator.load"):
        SharedAutonomyWrapper(gym.make("DSafeCarRacing-v0"))


def test_play_example_with_assist_runs_headless(tmp_path, capsys, tiny_models):
    import importlib.util
    from pathlib import Path

    ev, cp = tiny_models(8, 6, steps=4)
    ev.save(tmp_path / "ev.pt")
    cp.save(tmp_path / "cp.pt")
    path = Path(__file__).parent.parent / "examples" / "play.py"
    spec = importlib.util.spec_from_file_location("play_example", path)
    play = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(play)
    assert play.main(["--assist", "--evaluator", str(tmp_path / "ev.pt"), "--copilot", str(tmp_path / "cp.pt"),
                      "--max-steps", "6"]) == 0
    assert "6 steps" in capsys.readouterr().out


def test_sb3_agent_learns_under_assist(tmp_path, capsys, tiny_models):
    import importlib.util
    from pathlib import Path

    ev, cp = tiny_models(8, 6, steps=4)
    ev.save(tmp_path / "ev.pt")
    cp.save(tmp_path / "cp.pt")
    path = Path(__file__).parent.parent / "examples" / "train_sb3_under_assist.py"
    spec = importlib.util.spec_from_file_location("under_assist", path)
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    out = tmp_path / "ppo.zip"
    assert mod.main(["--timesteps", "64", "--evaluator", str(tmp_path / "ev.pt"), "--copilot", str(tmp_path / "cp.pt"),
                     "--out", str(out)]) == 0
    assert out.exists() and "copilot active" in capsys.readouterr().out


def test_the_trigger_fires_at_the_first_risky_replan_unless_auto_is_off():
    brake = GaussianCopilot(torch.tensor([[0.0, -1.0]] * 15), s=0.05, K=10)
    fired = lambda trace: [t for t, i in enumerate(trace) if i["assist"]["triggered"]]  # noqa: E731
    assert fired(run(wrapped(copilot=brake), 8))[0] == 0
    assert fired(run(wrapped(copilot=brake, trigger__auto=False), 8)) == []


def test_human_plan_is_anchored_on_the_human_command():
    from dsafe_agents.controller.selection import anchor_plan

    plan = np.zeros((6, 2), np.float32)
    out = anchor_plan(plan, np.array([0.4, -0.8], np.float32), fade=4)
    np.testing.assert_allclose(out[:, 0], [0.4, 0.3, 0.2, 0.1, 0.0, 0.0], atol=1e-6)
    np.testing.assert_allclose(anchor_plan(plan + 0.9, np.array([1.0, 1.0]), 4)[0], [1.0, 1.0])  # clipped in range
    # in the wrapper: the handed-over plan starts at the human's command (the scripted evaluator says steer 1)
    human = (0.25, 0.3)
    anchored = run(wrapped(), 1, human=human)[0]["assist"]["human_plan"]
    raw = run(wrapped(selection__anchor=False), 1, human=human)[0]["assist"]["human_plan"]
    np.testing.assert_allclose(anchored[0], human, atol=1e-6)
    np.testing.assert_allclose(raw[0], [1.0, 1.0], atol=1e-6)
    np.testing.assert_allclose(anchored[5:], raw[5:], atol=1e-6)


def test_request_takeover_with_the_risk_trigger_off():
    env = wrapped(trigger__auto=False)  # the scripted evaluator's plans are all risky
    trace = run(env, 4)
    assert not any(i["assist"]["triggered"] for i in trace) and trace[-1]["assist"]["risk"] > 0.5
    env.request_takeover()
    obs, _, _, _, info = env.step(np.array([0.0, 0.3], np.float32))  # step 4: a replanning instant
    assert info["assist"]["triggered"] and info["assist"]["phase"] == "handover"


def test_escalation_raises_the_ramp_when_the_human_plan_fails_the_certificate():
    steep = dict(authority__rho_min=0.1)  # ρ steps by 0.3 per replan, every 2 steps
    free = run(wrapped(selection__escalate=True, **steep), 8, human=(1.0, 1.0))
    fixed = run(wrapped(selection__escalate=False, **steep), 8, human=(1.0, 1.0))
    assert [round(i["assist"]["rho"], 3) for i in fixed] == [0.1, 0.1, 0.4, 0.4, 0.7, 0.7, 1.0, 1.0]
    assert fixed[0]["assist"]["plan_certificate"] <= 0  # the human's hard right turn, barely noised, leaves the road
    rhos = [i["assist"]["rho"] for i in free]
    assert rhos[0] == pytest.approx(0.55) and all(b >= a for a, b in zip(rhos, rhos[1:], strict=False))
    assert free[0]["assist"]["plan_rho"] == pytest.approx(0.55) and free[0]["assist"]["plan_certificate"] > 0
    hard = run(wrapped("hard_switch", selection__candidates=1), 2)  # no ramp to escalate; one candidate
    assert hard[0]["assist"]["plan_rho"] == 1.0


def test_a_plan_escalated_to_full_authority_does_not_undo_a_hand_back(monkeypatch):
    """Whether the car goes back is the trigger's call on the driver: a hand-back whose partially diffused plans
    fail the certificate (so the kept plan is the copilot's own, at ρ = 1) still ramps down to the human."""
    import dataclasses

    import dsafe_agents.controller.controller as controller_module

    real = controller_module.certified_plan
    monkeypatch.setattr(controller_module, "certified_plan",
                        lambda request: dataclasses.replace(real(request), rho=1.0, safe=True))
    env = wrapped(evaluator=ScriptedEvaluator(steer=0.0, throttle=0.3, t_pred=30), trigger__auto=False,
                  authority__release_time=0.2)
    env.reset(seed=0)
    env.request_takeover()
    phases = [i["assist"]["phase"] for i in run(env, 40, on_step=lambda t, e: t == 0 and e.request_takeover())]
    assert "copilot" in phases and "handback" in phases
    assert phases[-1] == "human" and phases.index("human", phases.index("handback")) > phases.index("handback")


def test_each_replan_while_assisting_is_handed_the_last_kept_plan_shifted_to_now(monkeypatch):
    import dsafe_agents.controller.controller as controller_module
    from dsafe_agents.controller.selection import shifted

    real, seen = controller_module.certified_plan, []

    def spy(request):
        kept = real(request)
        seen.append((request.previous, kept))
        return kept
    monkeypatch.setattr(controller_module, "certified_plan", spy)
    env = wrapped(trigger__auto=False)
    run(env, 8, on_step=lambda t, e: t == 0 and e.request_takeover())
    t_exec = PINNED["t_exec"]
    assert len(seen) >= 3 and seen[0][0] is None  # a takeover starts without a backup plan
    for (_, before), (previous, _) in zip(seen, seen[1:], strict=False):
        torch.testing.assert_close(previous.plan, shifted(before, t_exec).plan)  # one replan later


def test_each_method_plans_with_its_own_guidance_and_selection():
    from dsafe_agents.controller.methods import make_method
    from dsafe_agents.guidance import GuidanceConfig

    cfg = SharedAutonomyConfig()
    assert cfg.guidance.smoothness > 0  # the shipped guidance smooths
    assert make_method("diffusion_safe").guidance(cfg.guidance) == cfg.guidance
    assert make_method("no_guidance").guidance(cfg.guidance) == GuidanceConfig.off()  # the prior alone
    sel = make_method("no_guidance").selection(cfg.selection)
    assert sel.candidates == 1 and not sel.escalate
    assert not make_method("hard_switch").selection(cfg.selection).escalate
    assert make_method("diffusion_safe").selection(cfg.selection).escalate == cfg.selection.escalate
    np.testing.assert_allclose(make_method("simple_blend").execute(np.array([1.0, 0.0]), np.zeros(2), 0.25),
                               [0.75, 0.0])


def test_the_controller_runs_without_gym():
    from dsafe_agents import SharedAutonomyController

    env = gym.make("DSafeCarRacing-v0")
    obs, _ = env.reset(seed=2)
    ctrl = SharedAutonomyController(ScriptedEvaluator(steer=1.0, throttle=1.0, t_pred=30),
                                    GaussianCopilot(STRAIGHT_PLAN, s=0.2, K=10), BicycleModel(),
                                    config=SharedAutonomyConfig().override({**PINNED, "method": "diffusion_safe"}))
    with pytest.raises(RuntimeError, match="reset"):
        ctrl.decide([0.0, 0.3])
    ctrl.reset(certificate=env.unwrapped.certificate, seed=2)
    decisions = []
    for _ in range(4):
        d = ctrl.step(obs, [0.0, 0.3])
        decisions.append(d)
        obs, *_ = env.step(d.action)
    assert decisions[0].assist.triggered and decisions[0].assist.phase == "handover"
    assert decisions[0].assist.to_dict()["phase"] == "handover"
    wrapped_trace = run(wrapped(), 4, seed=2)
    for d, info in zip(decisions, wrapped_trace, strict=True):  # the wrapper is the same loop
        np.testing.assert_array_equal(d.action, info["executed_action"])


def test_the_wrapper_refuses_an_env_without_the_dsafe_contract():
    with pytest.raises(TypeError, match="Dict observation space"):
        SharedAutonomyWrapper(gym.make("CartPole-v1"), ScriptedEvaluator(), GaussianCopilot(STRAIGHT_PLAN),
                              BicycleModel())
    with pytest.raises(TypeError, match="certificate"):
        SharedAutonomyWrapper(gym.make("CarRacing-v3"), ScriptedEvaluator(), GaussianCopilot(STRAIGHT_PLAN),
                              BicycleModel())


def test_decisions_run_on_runtime_threads_and_restore_torch_setting(monkeypatch):
    import torch

    from dsafe_agents import SharedAutonomyController

    with pytest.raises(ValueError, match=r"runtime.threads must be an integer in 1..256 or null, got 0"):
        SharedAutonomyConfig().override({"runtime.threads": 0})
    env = gym.make("DSafeCarRacing-v0")
    obs, _ = env.reset(seed=2)
    seen = []
    for threads in (2, None):
        cfg = SharedAutonomyConfig().override({**PINNED, "runtime.threads": threads})
        ctrl = SharedAutonomyController(ScriptedEvaluator(t_pred=30), GaussianCopilot(STRAIGHT_PLAN, s=0.2, K=10),
                                        BicycleModel(), config=cfg)
        replan = ctrl._replan
        monkeypatch.setattr(ctrl, "_replan", lambda a, r=replan: (seen.append(torch.get_num_threads()), r(a))[1])
        ctrl.reset(certificate=env.unwrapped.certificate, seed=2)
        ctrl.step(obs, [0.0, 0.3])
        assert torch.get_num_threads() == 1  # the suite's own setting (conftest) is back after the decision
    assert seen == [2, 1]


def test_scripted_keys_follow_the_drivers_steering_through_the_keyboards_ramp_and_keep_to_a_pace():
    import importlib.util
    from pathlib import Path

    from dsafe_agents.drivers.manual import KeyboardDriver

    path = Path(__file__).parent.parent / "examples" / "play.py"
    spec = importlib.util.spec_from_file_location("play_example_ramp", path)
    play = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(play)

    class Commands:  # the driver the keys follow: a fixed steering target, full gas
        steer = 0.0

        def reset(self, env, seed=None):
            pass

        def act(self, obs, info):
            return np.array([self.steer, 1.0])

    script, keyboard = play.ScriptedKeys(max_speed=20.0), KeyboardDriver()
    script.driver = Commands()
    driver = play.KeyedDriver(keyboard, script)
    driver.reset(None, seed=0)
    steers = []
    for target in (0.2, 0.2, 0.2, 0.1, -0.6):
        script.driver.steer = target
        steers.append(float(driver.act(None, {"speed": 10.0})[0]))
    # each step the key that brings the ramped steering (0.25 a step) closest to the target; a tie: no key
    np.testing.assert_allclose(steers, [0.25, 0.0, 0.25, 0.0, -0.25])
    assert driver.act(None, {"speed": 10.0})[1] == 1.0 and driver.act(None, {"speed": 25.0})[1] == 0.0


def test_play_example_scripted_keys_drive_the_keyboard_driver(tmp_path, capsys, tiny_models):
    import importlib.util
    import re
    from pathlib import Path

    path = Path(__file__).parent.parent / "examples" / "play.py"
    spec = importlib.util.spec_from_file_location("play_example_keys", path)
    play = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(play)
    assert play.main(["--scripted-keys", "--max-steps", "30"]) == 0
    out = capsys.readouterr().out
    progress = int(re.search(r"progress (\d+)%", out).group(1))
    assert "30 steps" in out and progress > 0  # the script's Up key moved the car along the track
    ev, cp = tiny_models(8, 6, steps=4)
    ev.save(tmp_path / "ev.pt")
    cp.save(tmp_path / "cp.pt")
    assert play.main(["--assist", "--scripted-keys", "--evaluator", str(tmp_path / "ev.pt"), "--copilot",
                      str(tmp_path / "cp.pt"), "--max-steps", "6"]) == 0
    assert re.search(r"6 steps, .*takeovers \d+, copilot share [\d.]+%, [\d.]+ frames/s", capsys.readouterr().out)
    with pytest.raises(SystemExit):
        play.main(["--scripted-keys", "--out", str(tmp_path / "x.zarr")])
    with pytest.raises(SystemExit):
        play.main(["--scripted-keys", "--script-driver", "nobody"])
    assert "--script-driver" in capsys.readouterr().err


def test_the_history_encodes_each_image_once_per_distinct_encoder(monkeypatch):
    import copy

    from dsafe_agents.controller.history import ObservationHistory
    from dsafe_agents.copilot import Copilot, CopilotConfig
    from dsafe_agents.diffusion.unet import UNetConfig
    from dsafe_agents.evaluator import Evaluator, EvaluatorConfig
    from dsafe_agents.models.encoder import EncoderConfig, VisualAutoencoder

    torch.manual_seed(0)
    enc = VisualAutoencoder(EncoderConfig(latent_dim=8, channels=(4, 4, 4, 4)))
    unet = UNetConfig(channels=(8, 16), n_groups=4)
    ev = Evaluator(EvaluatorConfig(t_obs=3, t_pred=6, latent_dim=8, unet=unet), encoder=enc)
    cp = Copilot(CopilotConfig(t_obs=2, t_pred=4, latent_dim=8, unet=unet), encoder=copy.deepcopy(enc))
    calls = []
    orig = VisualAutoencoder.encode
    monkeypatch.setattr(VisualAutoencoder, "encode", lambda self, images: calls.append(self) or orig(self, images))
    obs = {"image": np.random.default_rng(0).integers(0, 255, (96, 96, 3), dtype=np.uint8),
           "state": np.zeros(5, np.float32)}
    shared = ObservationHistory([ev, cp])  # two encoder objects, the same weights: one encoding per image
    shared.record_observation(obs)
    assert len(calls) == 1 and enc.training is False
    assert np.array_equal(shared.window(cp, with_actions=False)[0]["latent"][-1],
                          cp.encoder.encode(obs["image"][None])[0].numpy())
    with torch.no_grad():
        cp.encoder.enc_fc.bias.add_(1.0)
    calls.clear()
    ObservationHistory([ev, cp]).record_observation(obs)  # different weights: each encodes
    assert len(calls) == 2
    enc.train()
    enc.encode(obs["image"][None])
    assert enc.training  # encode leaves a module in training mode as it found it


def test_the_config_names_the_overrides_its_loop_never_reads():
    recoverability = SharedAutonomyConfig().override({"trigger.kind": "recoverability"})
    unread = recoverability.unread(["trigger.risk.threshold", "margin.risk", "margin.clearance",
                                    "selection.intent_samples"])
    assert set(unread) == {"trigger.risk.threshold", "margin.risk"} and "recoverability" in unread["margin.risk"]
    risk = SharedAutonomyConfig().override({"trigger.kind": "risk"})
    assert set(risk.unread(["trigger.risk.threshold", "trigger.recovery.lookahead", "selection.intent_samples",
                            "trigger.recovery.steers"])) == {"trigger.recovery.lookahead", "selection.intent_samples"}
