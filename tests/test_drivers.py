"""Drivers: the expert's safety, the human presets' documented behaviour, adapters, bad output, manual input."""

import os

os.environ.setdefault("SDL_VIDEODRIVER", "dummy")

import gymnasium as gym
import numpy as np
import pytest

import dsafe_env  # noqa: F401
from dsafe_agents.data.rollout import run_episode
from dsafe_agents.drivers import (
    PRESETS,
    CallableDriver,
    ExpertDriver,
    HumanConfig,
    HumanDriver,
    PlanConfig,
    StaticMap,
    as_driver,
    make_driver,
)
from dsafe_agents.drivers.planning import Plan


@pytest.fixture(scope="module")
def env():
    e = gym.make("DSafeCarRacing-v0")
    yield e
    e.close()


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_expert_completes_a_clean_lap(env, seed):
    ep = run_episode(env, ExpertDriver(), seed)
    assert ep.lap_complete
    assert ep.collision_steps == 0 and ep.off_road_steps == 0
    assert ep.mean_speed > 20.0


def test_expert_plan_passes_obstacles_on_the_roomier_side(env):
    env.reset(seed=3)
    smap = StaticMap.from_env(env)
    plan = Plan(smap, PlanConfig())
    assert len(smap.obstacles) > 0
    for ox, oy, *_ in smap.obstacles:
        j = int(np.argmin(np.sum((plan.base - [ox, oy]) ** 2, axis=1)))
        lat = float(np.dot([ox, oy] - plan.base[j], plan.normals[j]))
        # the block sits on one side of the centreline; the path passes on the other, inside the road
        assert np.sign(plan.offsets[j]) == -np.sign(lat)
        assert abs(plan.offsets[j]) < smap.half_width
        # and the planned path is clear of the grown block (certificate positive there)
        assert smap.certificate.value(plan.points[j]) > 0.5


def test_distracted_leaves_the_road_where_average_does_not(env):
    avg = run_episode(env, HumanDriver("average"), 0)
    dis_driver = HumanDriver("distracted")
    dis = run_episode(env, dis_driver, 0)
    assert avg.off_road_steps == 0 and avg.collision_steps == 0 and avg.lap_complete
    assert dis.off_road_steps > 0
    assert any("lapse" in what for _, what in dis_driver.events)


def test_aggressive_collides_where_careful_does_not(env):
    careful = run_episode(env, HumanDriver("careful"), 0)
    aggressive_driver = HumanDriver("aggressive")
    aggressive = run_episode(env, aggressive_driver, 0)
    assert careful.safe and careful.lap_complete
    assert aggressive.collision_steps > 0
    assert aggressive_driver.late_obstacles, "the collision comes from an obstacle noticed late"


def test_the_persistent_impairments_outlast_an_intervention(env):
    env.reset(seed=3)
    blind = HumanDriver("obstacle_blind")
    blind.reset(env, seed=3)
    assert not np.any(blind.plan.offsets)  # the centre line, through every obstacle
    blind_run = run_episode(env, HumanDriver("obstacle_blind"), 3)
    assert blind_run.collision_steps > 0 and blind_run.off_road_steps == 0
    dozing = HumanDriver("dozing")
    run_episode(env, dozing, 0)
    lapses = [int(what.split()[1]) for _, what in dozing.events if what.startswith("lapse")]
    assert lapses and min(lapses) >= 15  # dozes of 1.5 s or more
    speeding = run_episode(env, HumanDriver("speeding"), 0)
    expert = run_episode(env, ExpertDriver(), 0)
    assert speeding.mean_speed > 1.25 * expert.mean_speed


def test_a_lapse_with_drift_lets_the_held_steering_wander():
    cfg = HumanConfig(lapse_rate=100.0, lapse_duration=(3.0, 3.0), lapse_drift=0.5, steer_noise=0.0)
    still = HumanConfig(lapse_rate=100.0, lapse_duration=(3.0, 3.0), lapse_drift=0.0, steer_noise=0.0)
    e = gym.make("DSafeCarRacing-v0")
    steers = {}
    for name, c in (("drift", cfg), ("still", still)):
        driver = HumanDriver(c)
        obs, info = e.reset(seed=0)
        driver.reset(e, seed=0)
        steers[name] = [float(driver.act(obs, info)[0]) for _ in range(20)]
    e.close()
    assert len(set(steers["still"][1:])) == 1  # the held command, unchanged
    assert np.std(np.diff(steers["drift"][1:])) > 0.05  # a random walk of 0.5 per square root of a second


def _drive_alerted(env, driver, seed, *, alert_from, steps):
    """Drive ``steps`` steps, with an alert in ``info["assist"]`` from step ``alert_from`` on (None: never)."""
    obs, info = env.reset(seed=seed)
    driver.reset(env, seed=seed)
    actions = []
    for t in range(steps):
        if alert_from is not None and t >= alert_from:
            info = {**info, "assist": {"alert": {"probability": 0.9, "time_to_failure_s": 2.0}}}
        actions.append(driver.act(obs, info))
        obs, _, term, trunc, info = env.step(actions[-1])
        if term or trunc:
            break
    return np.array(actions)


def test_a_responsive_driver_drives_as_its_preset_until_alerted_and_recovers_a_reaction_time_after(env):
    assert {"dozing_responsive", "obstacle_blind_responsive", "speeding_responsive"} <= set(PRESETS)
    plain = _drive_alerted(env, HumanDriver("dozing"), 0, alert_from=None, steps=200)
    unalerted = _drive_alerted(env, HumanDriver("dozing_responsive"), 0, alert_from=None, steps=200)
    np.testing.assert_array_equal(plain, unalerted)  # without an alert, exactly the preset
    dozing = HumanDriver("dozing_responsive")
    _drive_alerted(env, dozing, 0, alert_from=10, steps=200)
    alerted = [what for t, what in dozing.events if what.startswith("alerted")]
    assert len(alerted) == 1  # the first alert starts the reaction; later ones change nothing
    attentive_at = int(alerted[0].split()[-1])
    assert 10 + 5 <= attentive_at <= 10 + 15  # 0.5-1.5 s after the alert
    assert not [t for t, what in dozing.events if what.startswith("lapse") and t >= attentive_at]
    blind = HumanDriver("obstacle_blind_responsive")
    _drive_alerted(env, blind, 3, alert_from=None, steps=5)
    assert not np.any(blind.plan.offsets)
    _drive_alerted(env, blind, 3, alert_from=0, steps=20)
    assert np.any(blind.plan.offsets)  # attentive: the path now swerves round the obstacles


def test_human_driver_is_reproducible_from_the_seed(env):
    a = run_episode(env, HumanDriver("novice"), 3, record=True, max_steps=150)
    b = run_episode(env, HumanDriver("novice"), 3, record=True, max_steps=150)
    c = run_episode(env, HumanDriver("novice"), 4, record=True, max_steps=150)
    np.testing.assert_array_equal(a.data["action"], b.data["action"])
    assert not np.array_equal(a.data["action"][:100], c.data["action"][:100])


def test_styled_expert_is_safe_reproducible_and_broader_than_the_expert(env):
    """D_copilot's demonstrator: safe, the same for a seed, and braking and speed that the expert never shows."""
    expert = run_episode(env, ExpertDriver(), 1, record=True)
    a = run_episode(env, make_driver("expert:styled"), 1, record=True)
    b = run_episode(env, make_driver("expert:styled"), 1, record=True)
    c = run_episode(env, make_driver("expert:styled"), 2, record=True, max_steps=150)
    assert a.safe and a.lap_complete
    np.testing.assert_array_equal(a.data["action"], b.data["action"])
    assert not np.array_equal(a.data["action"][:150], c.data["action"])
    assert a.data["action"][:, 1].min() < expert.data["action"][:, 1].min() - 0.2  # it brakes harder


@pytest.mark.parametrize("kwargs", [{"speed_scale": (1.2, 0.8)}, {"brake_gain": (0.0, 0.1)},
                                    {"steer_noise": (-0.1, 0.0)}, {"speed_hold": (float("nan"), 1.0)}])
def test_style_config_validation(kwargs):
    from dsafe_agents.drivers.styled import StyleConfig

    with pytest.raises(ValueError, match=f"StyleConfig.{next(iter(kwargs))}"):
        StyleConfig(**kwargs)


def test_presets_cover_the_required_names():
    assert {"novice", "average", "distracted", "aggressive"} <= set(PRESETS)
    for name in PRESETS:
        assert make_driver(f"human:{name}").name == f"human:{name}"


@pytest.mark.parametrize(
    "kwargs", [{"reaction_delay": -1}, {"steer_noise": -0.1}, {"late_obstacle_prob": 1.5}, {"lapse_duration": (2, 1)},
               {"speed_scale": 0.0}, {"lapse_drift": -0.1}, {"alert_reaction": (2, 1)}]
)
def test_human_config_validation(kwargs):
    with pytest.raises(ValueError, match=next(iter(kwargs))):
        HumanConfig(**kwargs)


def test_unknown_driver_and_preset_are_refused():
    with pytest.raises(ValueError, match="unknown driver"):
        make_driver("pilot")
    with pytest.raises(ValueError, match="unknown human preset 'sleepy'"):
        make_driver("human:sleepy")


def test_nan_action_is_reported_with_driver_name_and_step(env):
    calls = {"n": 0}

    def flaky(obs):
        calls["n"] += 1
        return [0.0, 0.5] if calls["n"] <= 3 else [np.nan, 0.0]

    with pytest.raises(ValueError, match=r"driver 'flaky' returned a non-finite action .* at step 3"):
        run_episode(env, as_driver(flaky), 0)


def test_wrong_shape_is_reported_with_driver_name_and_step(env):
    with pytest.raises(ValueError, match=r"driver 'three' .* shape \(3,\) at step 0"):
        run_episode(env, CallableDriver(lambda obs: np.zeros(3), name="three"), 0)


def test_callable_adapter_drives(env):
    ep = run_episode(env, as_driver(lambda obs: np.array([0.0, 0.3])), 0, max_steps=20)
    assert ep.steps == 20 and ep.mean_speed > 0


def test_sb3_adapter_with_untrained_ppo(env, tmp_path):
    from stable_baselines3 import PPO

    from dsafe_agents.drivers.sb3 import SB3Driver, StateObservation

    model = PPO("MlpPolicy", StateObservation(gym.make("DSafeCarRacing-v0")), n_steps=64, seed=0, device="cpu")
    driver = as_driver(model)
    assert isinstance(driver, SB3Driver)
    ep = run_episode(env, driver, 0, record=True, max_steps=10)
    assert ep.steps == 10 and np.all(np.abs(ep.data["action"]) <= 1.0)
    path = tmp_path / "ppo.zip"
    model.save(path)
    loaded = make_driver(f"sb3:{path}")
    obs, info = env.reset(seed=0)
    np.testing.assert_allclose(loaded.act(obs, info), driver.act(obs, info), atol=1e-6)


def test_sb3_adapter_with_dict_observation_model(env):
    from stable_baselines3 import PPO

    model = PPO("MultiInputPolicy", gym.make("DSafeCarRacing-v0"), n_steps=64, seed=0, device="cpu")
    ep = run_episode(env, as_driver(model), 0, max_steps=3)
    assert ep.steps == 3


def _post(pygame, type_, **kw):
    pygame.event.post(pygame.event.Event(type_, **kw))


def test_keyboard_driver_maps_arrow_keys():
    import pygame

    from dsafe_agents.drivers.manual import KeyboardDriver

    k = KeyboardDriver(steer_max=0.6, steer_rate=0.25)
    k.reset()
    pygame.event.clear()
    np.testing.assert_allclose(k.act(), [0.0, 0.0])
    _post(pygame, pygame.KEYDOWN, key=pygame.K_RIGHT)
    _post(pygame, pygame.KEYDOWN, key=pygame.K_UP)
    np.testing.assert_allclose(k.act(), [0.25, 1.0])  # steering ramps at steer_rate
    np.testing.assert_allclose(k.act(), [0.5, 1.0])
    np.testing.assert_allclose(k.act(), [0.6, 1.0])  # saturates at steer_max
    _post(pygame, pygame.KEYUP, key=pygame.K_RIGHT)
    _post(pygame, pygame.KEYUP, key=pygame.K_UP)
    _post(pygame, pygame.KEYDOWN, key=pygame.K_DOWN)
    _post(pygame, pygame.KEYDOWN, key=pygame.K_LEFT)
    np.testing.assert_allclose(k.act(), [0.35, -1.0], atol=1e-6)  # back towards -0.6; brake
    _post(pygame, pygame.KEYDOWN, key=pygame.K_UP)
    assert k.act()[1] == 0.0  # gas and brake together cancel
    assert not k.quit_requested
    _post(pygame, pygame.KEYDOWN, key=pygame.K_ESCAPE)
    k.act()
    assert k.quit_requested


def test_joystick_driver_maps_stick_and_triggers():
    import pygame

    from dsafe_agents.drivers.manual import JoystickDriver

    j = JoystickDriver(dead_zone=0.1)
    j.reset()
    pygame.event.clear()
    np.testing.assert_allclose(j.act(), [0.0, 0.0])  # triggers at rest read 0
    _post(pygame, pygame.JOYAXISMOTION, joy=0, instance_id=0, axis=0, value=0.05)  # inside the dead zone
    _post(pygame, pygame.JOYAXISMOTION, joy=0, instance_id=0, axis=5, value=1.0)  # right trigger fully in
    np.testing.assert_allclose(j.act(), [0.0, 1.0])
    _post(pygame, pygame.JOYAXISMOTION, joy=0, instance_id=0, axis=0, value=-0.55)
    _post(pygame, pygame.JOYAXISMOTION, joy=0, instance_id=0, axis=4, value=0.0)  # left trigger half in
    _post(pygame, pygame.JOYAXISMOTION, joy=0, instance_id=0, axis=5, value=-1.0)  # right trigger released
    np.testing.assert_allclose(j.act(), [-0.5, -0.5], atol=1e-6)
    _post(pygame, pygame.JOYAXISMOTION, joy=1, instance_id=1, axis=0, value=1.0)  # another pad: ignored
    np.testing.assert_allclose(j.act(), [-0.5, -0.5], atol=1e-6)


def test_play_example_records_a_keyboard_run(tmp_path):
    import importlib.util

    import pygame

    from dsafe_agents.data.store import open_store

    spec = importlib.util.spec_from_file_location("play", os.path.join(os.path.dirname(__file__), "..", "examples",
                                                                          "play.py"))
    play = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(play)
    pygame.display.init()
    pygame.event.clear()
    pygame.event.post(pygame.event.Event(pygame.KEYDOWN, key=pygame.K_UP))  # the person holds the gas
    out = tmp_path / "mine.zarr"
    argv = ["--input", "keyboard", "--episodes", "1", "--max-steps", "6", "--seed", "5", "--out", str(out)]
    assert play.main(argv) == 0
    root = open_store(out)
    np.testing.assert_array_equal(root["meta/episode_ends"][:], [6])
    np.testing.assert_array_equal(root["meta/episode_seeds"][:], [5])
    np.testing.assert_array_equal(root["data/action"][:, 1], np.ones(6))
    assert root.attrs["drivers"][0]["name"] == "keyboard"
