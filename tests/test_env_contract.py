"""The envs' contract at its edges: bounded arguments, the end of an episode, reset options, bad actions,
one observation space for both envs (checked with SB3) and a display-only pygame."""

import re
import warnings
from pathlib import Path

import gymnasium as gym
import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env

import dsafe_env  # noqa: F401
from dsafe_env import car_racing, map_track
from dsafe_env.car_racing import MAX_SDF_CELLS, DSafeCarRacing, min_sdf_resolution
from dsafe_env.episode import EpisodeEndedError, EpisodeGuard
from dsafe_env.map_track import DSafeMapTrack
from dsafe_env.real.track_map import TrackMap
from dsafe_env.spaces import observation_space
from dsafe_env.validation import check_action

ENVS = {"DSafeCarRacing-v0": car_racing, "DSafeMapTrack-v0": map_track}
DOCS = Path(__file__).resolve().parents[1] / "docs" / "environment.md"


# ------------------------------------------------------------------ argument ranges
@pytest.mark.parametrize("env_id", ENVS)
def test_every_argument_has_a_range_that_takes_its_default_and_a_row_in_the_docs(env_id):
    module = ENVS[env_id]
    defaults, ranges = module._DEFAULTS, module.KWARG_RANGES
    assert set(ranges) == set(defaults)
    docs = DOCS.read_text()
    for name, default in defaults.items():
        assert ranges[name].accepts(default), name
        row = next((line for line in docs.splitlines() if line.startswith(f"| `{name}` |")
                    and f"`{default!r}`" in line and ranges[name].describe() in line), None)
        assert row is not None, f"docs/environment.md has no row | `{name}` | `{default!r}` | {ranges[name].describe()}"


@pytest.mark.parametrize(
    "name, value",
    [
        ("num_obstacles", 10**6),
        ("num_obstacles", 10**400),
        ("num_obstacles", True),
        ("start_clearance", 1e9),
        ("obstacle_length", 1e3),
        ("obstacle_spacing", 1e4),
        ("collision_margin", 7.0),
        ("sdf_margin", 1e4),
        ("sdf_resolution", 3.0),
        ("brake_scale", 2.0),
        ("terminate_off_road", 2.5),
        ("terminate_on_collision", "yes"),
        ("lap_complete_percent", float("inf")),
    ],
)
def test_car_racing_arguments_out_of_range_name_the_argument_value_and_range(name, value):
    expected = car_racing.KWARG_RANGES[name].describe()
    with pytest.raises(ValueError, match=re.escape(f"{name}={value!r} is out of range; expected {expected}")):
        gym.make("DSafeCarRacing-v0", **{name: value})


@pytest.mark.parametrize(
    "name, value",
    [
        ("map_seed", -1),
        ("speed_noise", 1e3),
        ("heading_rate_noise", 10.0),
        ("start_speed", 1e4),
        ("bicycle", "fast"),
        ("random_start", 1),
        ("lap_complete_percent", 0.0),
    ],
)
def test_map_track_arguments_out_of_range_name_the_argument_value_and_range(name, value):
    expected = map_track.KWARG_RANGES[name].describe()
    with pytest.raises(ValueError, match=re.escape(f"{name}={value!r} is out of range; expected {expected}")):
        gym.make("DSafeMapTrack-v0", **{name: value})


def test_map_track_margin_and_extent_are_checked_against_the_map():
    with pytest.raises(ValueError, match=r"collision_margin=100\.0 is out of range.*road half width"):
        DSafeMapTrack(collision_margin=100.0)
    road = np.zeros((10, 10), bool)
    road[2:8, 2:8] = True
    far = TrackMap(road, np.zeros_like(road), (2e4, 0.0), 1.0, np.array([[2e4 + 3, 3], [2e4 + 6, 3], [2e4 + 6, 6]]),
                   1.0)
    with pytest.raises(ValueError, match=r"track_map reaches 20009 world units.*within \+-9000"):
        DSafeMapTrack(track_map=far, collision_margin=0.0)


def test_sdf_resolution_is_held_to_a_cell_budget_before_any_allocation():
    with pytest.raises(ValueError, match=r"sdf_resolution=0\.001 with sdf_margin=20\.0 gives a certificate grid of up "
                                         r"to [\d,]+ cells, over the limit MAX_SDF_CELLS = 16,777,216"):
        gym.make("DSafeCarRacing-v0", sdf_resolution=1e-3)
    finest = min_sdf_resolution(20.0)
    DSafeCarRacing(sdf_resolution=finest)  # the finest resolution the budget allows still builds
    with pytest.raises(ValueError, match="MAX_SDF_CELLS"):
        DSafeCarRacing(sdf_resolution=0.99 * finest)
    with pytest.raises(ValueError, match=r"sdf_margin=0\.5 is out of range; expected at least two cells"):
        DSafeCarRacing(sdf_resolution=0.5, sdf_margin=0.5)


def test_the_exact_grid_is_checked_at_reset_and_a_failed_reset_leaves_a_clean_env(monkeypatch):
    env = DSafeCarRacing()
    env.reset(seed=0)
    monkeypatch.setattr(car_racing, "MAX_SDF_CELLS", 1000)
    with pytest.raises(ValueError, match=r"sdf_resolution=0\.5 gives this track a certificate grid of [\d,]+ cells"):
        env.reset(seed=1)
    with pytest.raises(RuntimeError, match="before reset"):
        env.step(np.zeros(2))
    monkeypatch.setattr(car_racing, "MAX_SDF_CELLS", MAX_SDF_CELLS)
    obs, info = env.reset(seed=1)
    assert env.observation_space.contains(obs) and info["on_road"]
    env.step(np.zeros(2))


def test_num_obstacles_is_exact_or_reset_says_how_many_fit():
    env = DSafeCarRacing(num_obstacles=50, render_mode="rgb_array")
    with pytest.raises(ValueError, match=r"num_obstacles=50 is more than fit on this track \(seed 0\): only \d+ fit "
                                         r"on its \d+-unit lap, obstacle_spacing=40\.0 apart"):
        env.reset(seed=0)
    with pytest.raises(RuntimeError, match="before reset"):
        env.step(np.zeros(2))
    assert env.render() is None
    env.close()
    # a long obstacle-free start leaves less room: an error instead of an episode with fewer obstacles
    with pytest.raises(ValueError, match=r"num_obstacles=20 .* only \d+ fit .* start_clearance=300\.0 kept free"):
        DSafeCarRacing(start_clearance=300.0, num_obstacles=20).reset(seed=0)
    for n in (0, 12):
        env = DSafeCarRacing(num_obstacles=n)
        env.reset(seed=3)
        assert len(env.obstacles) == n


# ------------------------------------------------------------------ end of an episode
def _hard_right(env):
    return np.array([1.0, 0.6], np.float32)


@pytest.mark.parametrize("make_raw", [lambda: DSafeCarRacing(terminate_off_road=2),
                                      lambda: DSafeMapTrack(terminate_off_road=2)])
def test_step_after_terminated_raises_until_reset(make_raw):
    env = make_raw()
    env.reset(seed=0)
    for _ in range(200):
        _, _, term, trunc, _ = env.step(_hard_right(env))
        if term:
            break
    assert term and not trunc
    with pytest.raises(EpisodeEndedError, match=r"after the episode ended \(terminated=True\).*reset\(\)"):
        env.step(np.zeros(2))
    assert issubclass(EpisodeEndedError, RuntimeError) and issubclass(EpisodeEndedError, gym.error.ResetNeeded)
    env.reset(seed=0)
    _, _, term, _, _ = env.step(np.zeros(2))
    assert not term


@pytest.mark.parametrize("env_id", ENVS)
def test_a_made_env_refuses_a_step_after_truncated_and_after_terminated(env_id):
    env = gym.make(env_id, max_episode_steps=3)
    env.reset(seed=0)
    for _ in range(3):
        _, _, term, trunc, _ = env.step(np.zeros(2, np.float32))
    assert trunc and not term
    with pytest.raises(EpisodeEndedError, match=rf"{env_id}\.step\(\) called after the episode ended \(truncated"):
        env.step(np.zeros(2, np.float32))
    env.reset(seed=0)
    env.step(np.zeros(2, np.float32))
    env = gym.make(env_id, terminate_off_road=1, max_episode_steps=-1)
    env.reset(seed=0)
    for _ in range(200):
        if env.step(_hard_right(env))[2]:
            break
    with pytest.raises(EpisodeEndedError, match=r"terminated=True"):
        env.step(np.zeros(2, np.float32))


@pytest.mark.parametrize("env_id", ENVS)
def test_the_guard_is_outside_the_time_limit_and_rebuilt_once_from_the_spec(env_id):
    def chain(env):
        out = [env]
        while hasattr(env, "env"):
            env = env.env
            out.append(env)
        return [type(e) for e in out]

    env = gym.make(env_id)
    types = chain(env)
    assert types.count(EpisodeGuard) == 1 and types.index(EpisodeGuard) < types.index(gym.wrappers.TimeLimit)
    assert chain(gym.make(env.spec)).count(EpisodeGuard) == 1


@pytest.mark.parametrize("env_id", ENVS)
def test_checkers_pass_on_made_envs_with_the_guard(env_id):
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        warnings.filterwarnings("ignore", category=DeprecationWarning)  # SWIG bindings of Box2D
        warnings.filterwarnings("ignore", message=".*is different from the unwrapped version.*")
        check_env(gym.make(env_id), skip_render_check=True)
        # gym.make's PassiveEnvChecker watches these steps, through an episode end and a reset
        env = gym.make(env_id, max_episode_steps=2)
        for _ in range(2):
            env.reset(seed=1)
            for _ in range(2):
                obs, *_ = env.step(env.action_space.sample())
                assert env.observation_space.contains(obs)


def test_a_vector_env_resets_its_ended_episodes_instead_of_stepping_them():
    envs = gym.make_vec("DSafeCarRacing-v0", num_envs=1, vectorization_mode="sync", max_episode_steps=2)
    envs.reset(seed=0)
    truncs = [envs.step(np.zeros((1, 2), np.float32))[3][0] for _ in range(5)]
    assert truncs == [False, True, False, False, True]  # step 3 is the autoreset
    envs.close()


# ------------------------------------------------------------------ reset options
def test_reset_options_unknown_keys_are_named():
    env = gym.make("DSafeCarRacing-v0")
    env.reset(seed=0, options=None)
    env.reset(seed=0, options={})
    with pytest.raises(ValueError, match=r"unknown reset option\(s\) \['start_speed'\] for DSafeCarRacing; "
                                         r"supported options: 'start_pose'"):
        env.reset(seed=0, options={"start_speed": 3.0, "start_pose": (0.0, 0.0, 0.0)})
    with pytest.raises(ValueError, match=r"must be a dict or None, got 'fast'"):
        env.reset(seed=0, options="fast")
    m = gym.make("DSafeMapTrack-v0")
    with pytest.raises(ValueError, match=r"unknown reset option\(s\) \['speed'\].*'start_pose'.*'start_index'"):
        m.reset(seed=0, options={"speed": 3, "start_index": 0})
    obs, _ = m.reset(seed=0, options={"start_index": 5})  # the supported options still work
    np.testing.assert_allclose(obs["state"][:2], m.unwrapped.track_centerline[5], atol=1e-4)


# ------------------------------------------------------------------ actions
BAD_ACTIONS = [
    np.array([0.5 + 1j, 0.0]),
    [0.5 + 0j, 0.0],
    {"steer": 0.0, "gas": 1.0},
    "left",
    ["0.1", "0.2"],
    object(),
    [True, False],
    [[0.1, 0.2], 0.3],
    [None, 0.0],
]


@pytest.mark.parametrize("action", BAD_ACTIONS, ids=lambda a: type(a).__name__)
@pytest.mark.parametrize("env_id", ENVS)
def test_non_real_actions_are_refused_naming_the_action(env_id, action):
    env = gym.make(env_id)
    env.reset(seed=0)
    with pytest.raises(ValueError, match=r"action must be a real numeric array") as e:
        env.step(action)
    assert repr(action) in str(e.value)


def test_check_action_keeps_its_signature_and_accepts_real_numbers():
    with pytest.raises(ValueError, match=r"^human action must be a real numeric array .*\{'a': 1\}"):
        check_action({"a": 1}, "human action")
    np.testing.assert_array_equal(check_action([2, -3]), [1.0, -1.0])
    np.testing.assert_array_equal(check_action(np.array([0.25, 0.5], np.float16)), [0.25, 0.5])
    assert check_action((np.uint8(1), 0.5)).dtype == np.float64


# ------------------------------------------------------------------ one observation space
def test_both_envs_share_one_observation_space():
    a, b = gym.make("DSafeCarRacing-v0"), gym.make("DSafeMapTrack-v0")
    assert a.observation_space == b.observation_space == observation_space()
    assert a.action_space == b.action_space


@pytest.mark.parametrize("train_on, run_on", [("DSafeCarRacing-v0", "DSafeMapTrack-v0"),
                                              ("DSafeMapTrack-v0", "DSafeCarRacing-v0")])
def test_an_sb3_policy_trained_on_one_env_loads_and_predicts_on_the_other(tmp_path, train_on, run_on):
    from stable_baselines3 import PPO

    # episodes of 4 steps: SB3's vec env resets the ended episodes inside the rollout
    model = PPO("MultiInputPolicy", gym.make(train_on, max_episode_steps=4), n_steps=8, batch_size=8, n_epochs=1,
                seed=0, device="cpu")
    model.learn(total_timesteps=8)
    model.save(tmp_path / "ppo")
    other = gym.make(run_on)
    loaded = PPO.load(tmp_path / "ppo", env=other, device="cpu")  # SB3 checks that the spaces are equal
    obs, _ = other.reset(seed=0)
    action, _ = loaded.predict(obs, deterministic=True)
    assert action.shape == (2,) and other.action_space.contains(action.astype(np.float32))
    other.step(action)


# ------------------------------------------------------------------ rendering
@pytest.mark.parametrize("env_id", ENVS)
def test_rendering_initialises_the_display_only(monkeypatch, env_id):
    import pygame

    monkeypatch.setenv("SDL_AUDIODRIVER", "dummy")  # audio would open here: pygame.init() would start the mixer
    pygame.quit()

    def refuse(*args, **kwargs):
        raise AssertionError("rendering called pygame.init()")

    monkeypatch.setattr(pygame, "init", refuse)
    env = gym.make(env_id, render_mode="rgb_array")
    env.reset(seed=0)
    assert env.render().ndim == 3
    assert not pygame.display.get_init() and pygame.mixer.get_init() is None
    human = gym.make(env_id, render_mode="human")
    human.reset(seed=0)
    human.step(np.zeros(2, np.float32))
    assert pygame.display.get_init()
    assert pygame.mixer.get_init() is None and not pygame.font.get_init()
    human.close()
