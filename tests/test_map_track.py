"""DSafeMapTrack-v0: the DSafeCarRacing-v0 contract on a photo-derived map, with the bicycle car."""

import os

os.environ.setdefault("SDL_VIDEODRIVER", "dummy")

import warnings  # noqa: E402

import gymnasium as gym  # noqa: E402
import numpy as np  # noqa: E402
import pytest  # noqa: E402
from gymnasium.utils.env_checker import check_env  # noqa: E402
from stable_baselines3.common.env_checker import check_env as sb3_check_env  # noqa: E402

import dsafe_env  # noqa: E402,F401
from dsafe_env.kinematics import BicycleParams, bicycle_step  # noqa: E402
from dsafe_env.map_track import DSafeMapTrack, default_track_map  # noqa: E402

INFO_KEYS = ("sdf", "on_road", "off_road", "collision", "progress", "lap_complete", "speed")


def test_checkers_pass_without_warnings():
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        check_env(gym.make("DSafeMapTrack-v0").unwrapped, skip_render_check=True)
        sb3_check_env(gym.make("DSafeMapTrack-v0"), warn=True)


def test_contract_matches_dsafe_car_racing():
    env = gym.make("dsafe_env:DSafeMapTrack-v0")
    assert env.spec.max_episode_steps == 1000
    assert env.action_space == gym.spaces.Box(-1.0, 1.0, (2,), np.float32)
    obs_space = env.observation_space
    assert obs_space["image"] == gym.spaces.Box(0, 255, (96, 96, 3), np.uint8)
    assert obs_space["state"].shape == (5,) and obs_space["state"].dtype == np.float32
    obs, info = env.reset(seed=0)
    assert obs_space.contains(obs) and set(INFO_KEYS) <= set(info)
    assert info["on_road"] and info["sdf"] > 0 and not info["collision"]
    u = env.unwrapped
    assert u.metadata["render_fps"] == 10
    assert u.track_centerline.shape[1] == 2 and u.track_half_width > 0 and len(u.obstacles) > 0
    np.testing.assert_allclose(u.car_state(), obs["state"], rtol=1e-6)
    for ob in u.obstacles:
        assert ob.corners().shape == (4, 2) and float(ob.signed_distance(np.array([ob.x, ob.y]))) < 0
    # the car is drawn like DSafeCarRacing's: blue, at row 76, on a grey road
    assert tuple(obs["image"][76, 47]) == (20, 40, 220) and tuple(obs["image"][40, 47]) == (102, 102, 102)


def test_steps_with_the_bicycle_model_when_noise_is_off():
    env = gym.make("DSafeMapTrack-v0", speed_noise=0.0, heading_rate_noise=0.0, start_speed=10.0)
    obs, _ = env.reset(seed=1)
    p = BicycleParams()
    q = np.array([*obs["state"][:3].astype(np.float64), 10.0, 0.0])
    q[:3] = env.unwrapped.car_state()[:3]
    for a in np.array([[0.5, 0.3], [1.0, 0.0], [-1.0, -0.5], [0.0, 1.0]]):
        q = bicycle_step(q, a, p)
        obs, *_ = env.step(a.astype(np.float32))
        s = env.unwrapped.car_state()
        np.testing.assert_allclose(s[:2], q[:2], atol=1e-9)
        assert abs((s[2] - q[2] + np.pi) % (2 * np.pi) - np.pi) < 1e-9
        np.testing.assert_allclose(s[3:], q[3] * np.array([np.cos(q[2]), np.sin(q[2])]), atol=1e-9)
    # a_s = +1 steers right: the heading decreases
    env.reset(seed=1)
    th0 = env.unwrapped.car_state()[2]
    for _ in range(5):
        env.step(np.array([1.0, 0.5], dtype=np.float32))
    assert (env.unwrapped.car_state()[2] - th0 + np.pi) % (2 * np.pi) - np.pi < -0.05


def test_seeded_noise_is_deterministic():
    actions = np.random.default_rng(0).uniform([-1, 0], [1, 1], (30, 2)).astype(np.float32)

    def run(seed):
        env = gym.make("DSafeMapTrack-v0", random_start=True)
        obs, _ = env.reset(seed=seed)
        states = [obs["state"]]
        for a in actions:
            obs, _, term, trunc, _ = env.step(a)
            states.append(obs["state"])
            if term or trunc:
                break
        return np.array(states)

    np.testing.assert_array_equal(run(4), run(4))
    a, b = run(4), run(5)
    assert len(a) > 5 and (a.shape != b.shape or not np.array_equal(a, b))


def test_a_lap_with_the_centerline_driver():
    from dsafe_agents.drivers import CenterlineDriver

    env = gym.make("DSafeMapTrack-v0")
    obs, info = env.reset(seed=0)
    driver = CenterlineDriver()
    driver.reset(env)
    total = 0.0
    for _ in range(1000):
        obs, r, term, trunc, info = env.step(driver.act(obs, info))
        total += r
        if term or trunc:
            break
    assert info["lap_complete"] and term and info["progress"] >= 0.95
    assert total > 0


def test_collision_leaving_the_map_and_off_road():
    env = gym.make("DSafeMapTrack-v0", speed_noise=0.0, heading_rate_noise=0.0, terminate_on_collision=True)
    u = env.unwrapped
    ob = u.obstacles[0]
    fwd = np.array([np.cos(ob.heading), np.sin(ob.heading)])
    start = np.array([ob.x, ob.y]) - 8.0 * fwd
    env.reset(seed=0, options={"start_pose": (*start, ob.heading)})
    for _ in range(20):
        _, _, term, _, info = env.step(np.array([0.0, 0.6], dtype=np.float32))
        if term:
            break
    assert info["collision"] and term and info["sdf"] < 0.5
    # straight out through the grass and off the map
    x, y = u.track_centerline[0]  # on the bottom straight, facing the photo's bottom edge
    env.reset(seed=0, options={"start_pose": (x, y, -np.pi / 2)})
    off_road = False
    for _ in range(200):
        _, r, term, _, info = env.step(np.array([0.0, 1.0], dtype=np.float32))
        off_road |= info["off_road"]
        if term:
            break
    assert term and r == -100.0 and off_road and info["sdf"] < 0


def test_map_from_a_saved_file_and_rendering(tmp_path):
    path = tmp_path / "map.npz"
    default_track_map(0).save(path)
    env = gym.make("DSafeMapTrack-v0", track_map=str(path), render_mode="rgb_array")
    env.reset(seed=0)
    env.unwrapped.set_overlay("plan", env.unwrapped.track_centerline[:40], color=(255, 255, 0))
    frame = env.render()
    assert frame.ndim == 3 and frame.shape[2] == 3 and np.any(np.all(frame == (255, 255, 0), axis=-1))
    env.unwrapped.clear_overlays()
    assert env.unwrapped.overlays == {}


@pytest.mark.parametrize(
    "kwargs, match",
    [
        ({"wheels": 4}, "unknown argument"),
        ({"collision_margin": -1.0}, "collision_margin"),
        ({"speed_noise": float("nan")}, "speed_noise"),
        ({"bicycle": {"dt": 0.05}}, "dt"),
        ({"bicycle": {"wingspan": 1.0}}, "bicycle"),
        ({"track_map": "/nonexistent.npz"}, "track_map"),
        ({"track_map": 3}, "track_map"),
        ({"terminate_off_road": 0}, "terminate_off_road"),
        ({"lap_complete_percent": 1.5}, "lap_complete_percent"),
        ({"random_start": "yes"}, "random_start"),
        ({"render_mode": "ascii"}, "render_mode"),
    ],
)
def test_bad_arguments_name_themselves(kwargs, match):
    with pytest.raises(ValueError, match=match):
        DSafeMapTrack(**kwargs)


def test_bad_reset_and_step_input():
    env = DSafeMapTrack()
    with pytest.raises(RuntimeError, match="reset"):
        env.step(np.zeros(2, dtype=np.float32))
    with pytest.raises(ValueError, match="outside the map"):
        env.reset(options={"start_pose": (1e4, 0.0, 0.0)})
    with pytest.raises(ValueError, match="start_index"):
        env.reset(options={"start_index": 10**6})
    with pytest.raises(ValueError, match="unknown reset option"):
        env.reset(options={"speed": 3})
    env.reset(seed=0)
    with pytest.raises(ValueError, match="finite"):
        env.step(np.array([np.nan, 0.0]))
    with pytest.raises(ValueError, match="shape"):
        env.step(np.zeros(3))


def test_a_map_without_obstacles():
    from dsafe_env.real import SyntheticTrackConfig, TrackMap, synthetic_track_photo

    photo = synthetic_track_photo(SyntheticTrackConfig(num_obstacles=0, pixels_per_unit=2.0), seed=2)
    track = TrackMap.from_image(photo.image, photo.homography, resolution=1.0)
    env = gym.make("DSafeMapTrack-v0", track_map=track)
    obs, info = env.reset(seed=0)
    assert env.unwrapped.obstacles == [] and not info["collision"]
    for _ in range(10):
        obs, _, _, _, info = env.step(np.array([0.0, 1.0], dtype=np.float32))
        assert not info["collision"] and info["on_road"]
    assert env.observation_space.contains(obs)
