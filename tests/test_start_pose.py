"""DSafeCarRacing-v0's ``start_pose`` reset option: the car at standstill at a pose, the seed's track unchanged."""

import gymnasium as gym
import numpy as np
import pytest

import dsafe_env  # noqa: F401
from dsafe_env.car_racing import wrap_angle

# reset(seed=0) without options, on the start line: the car's state, the first obstacle [x, y, heading] and the
# sum of the observation's pixels
SEED0_STATE = [220.3853759765625, -52.1635627746582, 1.4817755222320557, 0.0, 0.0]
SEED0_OBSTACLE = [161.1795, 18.004, 3.0674]
SEED0_IMAGE_SUM = 3581184


@pytest.fixture(scope="module")
def env():
    e = gym.make("DSafeCarRacing-v0")
    yield e
    e.close()


def test_a_reset_without_options_is_unchanged(env):
    obs, info = env.reset(seed=0)
    np.testing.assert_allclose(obs["state"], SEED0_STATE, rtol=0, atol=1e-5)
    np.testing.assert_allclose(env.unwrapped.obstacles[0].as_array()[:3], SEED0_OBSTACLE, atol=1e-3)
    assert int(obs["image"].sum()) == SEED0_IMAGE_SUM and info["speed"] == 0.0


def test_the_start_lines_own_pose_gives_the_start_lines_observation(env):
    obs, _ = env.reset(seed=0)
    u = env.unwrapped
    pose = [*u.track_centerline[0], u.track_headings[0]]
    posed, _ = env.reset(seed=0, options={"start_pose": pose})
    np.testing.assert_allclose(posed["state"], obs["state"], atol=1e-5)  # theta convention: hull angle + pi/2
    assert np.array_equal(posed["image"], obs["image"])


def test_the_car_starts_at_the_pose_at_standstill_on_the_seeds_track(env):
    env.reset(seed=3)
    u = env.unwrapped
    obstacles, centerline = [o.as_array() for o in u.obstacles], u.track_centerline.copy()
    k = len(centerline) // 3
    pose = [*centerline[k], float(u.track_headings[k]) + 1.0]
    obs, info = env.reset(seed=3, options={"start_pose": pose})
    np.testing.assert_allclose(obs["state"][:3], [*pose[:2], wrap_angle(pose[2])], atol=1e-4)
    assert info["speed"] == 0.0 and np.all(obs["state"][3:] == 0)
    assert np.allclose([o.as_array() for o in u.obstacles], obstacles) and np.array_equal(u.track_centerline,
                                                                                         centerline)
    assert info["sdf"] == pytest.approx(u.certificate.value(np.array(pose[:2])))
    for _ in range(3):  # standing still, the car stays put: its wheels start where their joints hold them
        obs, *_ = env.step(np.zeros(2))
    np.testing.assert_allclose(obs["state"][:3], [*pose[:2], wrap_angle(pose[2])], atol=1e-3)
    for _ in range(10):  # and full throttle drives it along theta
        obs, *_ = env.step(np.array([0.0, 1.0]))
    v = obs["state"][3:]
    assert np.hypot(*v) > 5 and np.dot(v / np.hypot(*v), [np.cos(pose[2]), np.sin(pose[2])]) > 0.95


@pytest.mark.parametrize("pose, match", [
    ([0.0, 0.0], "start_pose=\\[0.0, 0.0\\] is invalid"),
    ([0.0, np.nan, 0.0], "is out of range"),
    ([400.0, 0.0, 0.0], "start_pose=\\[400.0, 0.0, 0.0\\] is out of range; expected .*playfield"),
    (["a", 0.0, 0.0], "is invalid"),
    ([True, 0.0, 0.0], "is invalid"),
    (np.array(1.0), "is invalid"),
    ("0 0 0", "start_pose='0 0 0' is invalid"),
])
def test_a_bad_pose_raises_naming_it_and_leaves_the_env_as_it_was(env, pose, match):
    obs, _ = env.reset(seed=0)
    with pytest.raises(ValueError, match=match):
        env.reset(seed=1, options={"start_pose": pose})
    after, *_ = env.step(np.zeros(2))  # the previous episode goes on
    np.testing.assert_allclose(after["state"][:2], obs["state"][:2], atol=0.5)
