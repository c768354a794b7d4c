"""DSafeCarRacing-v0: spaces, checkers, determinism, certificate on the real track, events, bad input."""

import warnings

import gymnasium as gym
import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env
from stable_baselines3.common.env_checker import check_env as sb3_check_env

import dsafe_env  # noqa: F401
from dsafe_agents.drivers import CenterlineDriver
from dsafe_env.car_racing import DSafeCarRacing


def make(**kw):
    return gym.make("DSafeCarRacing-v0", **kw)


def test_registered_both_ways_and_spaces():
    env = gym.make("dsafe_env:DSafeCarRacing-v0")
    assert env.action_space.shape == (2,) and env.action_space.dtype == np.float32
    assert np.all(env.action_space.low == -1) and np.all(env.action_space.high == 1)
    obs, info = env.reset(seed=3)
    assert obs["image"].shape == (96, 96, 3) and obs["image"].dtype == np.uint8
    assert obs["state"].shape == (5,) and obs["state"].dtype == np.float32
    assert env.observation_space.contains(obs)
    for key in ("sdf", "on_road", "off_road", "collision", "progress", "lap_complete", "speed"):
        assert key in info
    assert info["on_road"] and not info["off_road"] and info["sdf"] > 0


def test_gymnasium_and_sb3_checkers_pass_without_warnings():
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        warnings.filterwarnings("ignore", category=DeprecationWarning)  # SWIG bindings of Box2D
        check_env(make().unwrapped, skip_render_check=True)
        sb3_check_env(make(), warn=True)


def test_determinism_same_seed_same_everything():
    rng = np.random.default_rng(0)
    actions = rng.uniform(-1, 1, size=(40, 2)).astype(np.float32)
    runs = []
    for _ in range(2):
        env = make()
        obs, info = env.reset(seed=11)
        trace = [(obs, info)]
        for a in actions:
            obs, r, term, trunc, info = env.step(a)
            trace.append((obs, info, r))
        u = env.unwrapped
        runs.append((trace, u.track_centerline.copy(), [o.as_array() for o in u.obstacles], u.certificate.grid.copy()))
    (t1, c1, o1, g1), (t2, c2, o2, g2) = runs
    np.testing.assert_array_equal(c1, c2)
    np.testing.assert_array_equal(np.array(o1), np.array(o2))
    np.testing.assert_array_equal(g1, g2)
    for a, b in zip(t1, t2, strict=True):
        np.testing.assert_array_equal(a[0]["image"], b[0]["image"])
        np.testing.assert_array_equal(a[0]["state"], b[0]["state"])
        assert a[1:] == b[1:]


def test_different_seeds_give_different_tracks_and_obstacles():
    env = make()
    env.reset(seed=1)
    c1 = env.unwrapped.track_centerline.copy()
    env.reset(seed=2)
    assert c1.shape != env.unwrapped.track_centerline.shape or not np.allclose(c1, env.unwrapped.track_centerline)
    assert len(env.unwrapped.obstacles) == 6


def _obstacle_free_centreline(u, extra=2.0):
    """Centreline indices farther than the road half width plus ``extra`` from every obstacle."""
    c = u.track_centerline
    far = np.ones(len(c), bool)
    for ob in u.obstacles:
        far &= ob.signed_distance(c) > u.track_half_width + u.config["collision_margin"] + extra
    return far


def _normals(u):
    h = u.track_headings
    return np.stack([-np.sin(h), np.cos(h)], axis=1)  # left of the driving direction


def _isolated(u, p, dist):
    """Points of p farther than dist from every centreline point (not near another part of the track)."""
    d = np.linalg.norm(p[:, None, :] - u.track_centerline[None, :, :], axis=-1).min(axis=1)
    return d > dist - 1e-6


def _straight(u):
    """Centreline indices on nearly straight road (heading change < 0.05 rad over +-3 points)."""
    h = np.unwrap(u.track_headings)
    return np.abs(np.roll(h, -3) - np.roll(h, 3)) < 0.05


@pytest.mark.parametrize("seed", [0, 5])
def test_certificate_on_the_simulated_track(seed):
    env = make()
    env.reset(seed=seed)
    u = env.unwrapped
    cert, hw, res = u.certificate, u.track_half_width, u.config["sdf_resolution"]
    c = u.track_centerline
    free = _obstacle_free_centreline(u)
    v = cert.value(c[free])
    assert np.all(v > 0)
    # on straight stretches the centreline is one half width from the edge
    straight = free & _straight(u)
    assert straight.sum() > 20
    assert np.median(np.abs(cert.value(c[straight]) - hw)) < res
    # zero crossing at the road edge, along the normal, within one cell
    n = _normals(u)
    for side in (-1.0, 1.0):
        offs = np.linspace(hw - 2, hw + 2, 81)
        pts = c[straight][:, None, :] + side * offs[None, :, None] * n[straight][:, None, :]
        vals = cert.value(pts)
        crossing = offs[np.argmax(vals <= 0, axis=1)]
        ok = _isolated(u, pts[:, -1], hw + 2)
        assert ok.sum() > 10
        assert np.all(np.abs(crossing[ok] - hw) <= res + 1e-6)
    # grass, away from any other part of the track: negative, about the distance to the edge
    grass = c[straight] + (hw + 3.0) * n[straight]
    iso = _isolated(u, grass, hw + 3.0)
    assert np.all(cert.value(grass[iso]) < 0)
    np.testing.assert_allclose(cert.value(grass[iso]), -3.0, atol=res)
    # every obstacle: negative inside, by at least the collision margin
    for ob in u.obstacles:
        assert cert.value(ob.center) < -u.config["collision_margin"]
        assert np.all(cert.value(ob.corners()) < 0)


def test_obstacles_on_road_with_a_gap_and_never_at_the_start():
    env = make(num_obstacles=8)
    for seed in range(4):
        env.reset(seed=seed)
        u = env.unwrapped
        start = u.track_centerline[0]
        for ob in u.obstacles:
            assert np.linalg.norm(ob.center - start) > 30
            lateral = np.min(np.linalg.norm(u.track_centerline - ob.center, axis=1))
            assert lateral + ob.width / 2 <= u.track_half_width + 1e-6
            # the wider gap beside the block leaves room for the car's centre
            assert u.track_half_width - ob.width / 2 + lateral - u.config["collision_margin"] > 3.0


def _drive(env, policy, steps, seed=0):
    obs, info = env.reset(seed=seed)
    infos = [info]
    done = False
    for _ in range(steps):
        obs, r, term, trunc, info = env.step(policy(env, obs))
        infos.append(info)
        if term or trunc:
            done = True
            break
    return infos, done, term if done else False


def _aim_at_first_obstacle(env, obs):
    x, y, th = obs["state"][:3]
    ob = env.unwrapped.obstacles[0]
    c = env.unwrapped.track_centerline
    i = int(np.argmin(np.linalg.norm(c - [x, y], axis=1)))
    target = ob.center if np.hypot(ob.x - x, ob.y - y) < 25 else c[(i + 4) % len(c)]
    err = (np.arctan2(target[1] - y, target[0] - x) - th + np.pi) % (2 * np.pi) - np.pi
    speed = np.hypot(*obs["state"][3:])
    return np.array([np.clip(-1.5 * err, -1, 1), np.clip(0.1 * (20 - speed), -1, 1)], np.float32)


def test_driving_into_an_obstacle_raises_collision_and_can_terminate():
    infos, _, _ = _drive(make(), _aim_at_first_obstacle, 400)
    assert any(i["collision"] for i in infos)
    infos, done, term = _drive(make(terminate_on_collision=True), _aim_at_first_obstacle, 400)
    assert done and term and infos[-1]["collision"]
    assert sum(i["collision"] for i in infos) == 1


def test_steering_onto_grass_raises_off_road_and_can_terminate():
    def hard_right(env, obs):
        return np.array([1.0, 0.6], np.float32)

    infos, _, _ = _drive(make(), hard_right, 60)
    assert infos[0]["on_road"] and any(i["off_road"] and i["sdf"] < 0 for i in infos)
    infos, done, term = _drive(make(terminate_off_road=3), hard_right, 200)
    assert done and term
    assert all(i["off_road"] for i in infos[-3:]) and not infos[-4]["off_road"]


def test_a_lap_completes_and_terminates():
    env = make(num_obstacles=0)
    driver = CenterlineDriver()
    obs, info = env.reset(seed=0)
    driver.reset(env)
    for _ in range(1000):
        obs, r, term, trunc, info = env.step(driver.act(obs, info))
        if term or trunc:
            break
    assert term and info["lap_complete"] and info["progress"] > 0.95


def test_render_modes_headless():
    env = make(render_mode="rgb_array")
    env.reset(seed=0)
    env.unwrapped.set_overlay("plan", np.array([[0.0, 0.0], [10.0, 10.0]]), color=(255, 0, 255))
    env.unwrapped.set_overlay("ghost", np.array([0.0, 0.0, 0.0]), kind="car")
    frame = env.render()
    assert frame.ndim == 3 and frame.shape[2] == 3 and frame.dtype == np.uint8
    assert (frame == [220, 20, 20]).all(axis=-1).any()  # obstacles drawn in red
    assert (frame == [255, 0, 255]).all(axis=-1).any()  # the overlay is drawn
    human = make(render_mode="human")
    human.reset(seed=0)
    human.step(np.zeros(2, np.float32))
    human.close()


def test_obs_image_shows_road_and_obstacles():
    env = make(num_obstacles=0)
    obs, _ = env.reset(seed=0)
    img = obs["image"]
    assert (img == [102, 102, 102]).all(axis=-1).mean() > 0.1  # road under and ahead of the car
    assert (img == [20, 40, 220]).all(axis=-1).any()  # the car


def test_bad_actions():
    env = make()
    with pytest.raises(gym.error.ResetNeeded):
        env.step(np.zeros(2, np.float32))
    raw = DSafeCarRacing()
    with pytest.raises(RuntimeError, match="reset"):
        raw.step(np.zeros(2))
    env.reset(seed=0)
    with pytest.raises(ValueError, match="finite"):
        env.step(np.array([np.nan, 0.0], np.float32))
    with pytest.raises(ValueError, match="finite"):
        env.step(np.array([0.0, np.inf], np.float32))
    with pytest.raises(ValueError, match="shape"):
        env.step(np.zeros(3, np.float32))


def test_out_of_range_actions_are_clipped():
    a, b = make().unwrapped, make().unwrapped
    a.reset(seed=4)
    b.reset(seed=4)
    for _ in range(5):
        oa = a.step(np.array([5.0, -3.0]))
        ob = b.step(np.array([1.0, -1.0]))
    np.testing.assert_array_equal(oa[0]["state"], ob[0]["state"])


@pytest.mark.parametrize(
    "kwargs, name",
    [
        ({"num_obstacles": -1}, "num_obstacles"),
        ({"num_obstacles": 2.5}, "num_obstacles"),
        ({"sdf_resolution": 0.0}, "sdf_resolution"),
        ({"sdf_resolution": -1.0}, "sdf_resolution"),
        ({"obstacle_width": 20.0}, "obstacle_width"),
        ({"terminate_off_road": 0}, "terminate_off_road"),
        ({"lap_complete_percent": 1.5}, "lap_complete_percent"),
        ({"collision_margin": float("nan")}, "collision_margin"),
        ({"render_mode": "rgb"}, "render_mode"),
        ({"no_such_option": 1}, "no_such_option"),
    ],
)
def test_invalid_kwargs_name_the_argument(kwargs, name):
    with pytest.raises(ValueError, match=name):
        gym.make("DSafeCarRacing-v0", **kwargs)


def test_failed_track_generation_is_retried_then_reported(monkeypatch):
    env = DSafeCarRacing()
    env.reset(seed=7)
    expected = env.track_centerline.copy()
    original = DSafeCarRacing._create_track
    def flaky(self):
        self._test_calls = getattr(self, "_test_calls", 0) + 1
        if self._test_calls == 1:  # the first attempt fails after drawing from the rng, like CarRacing's
            self.np_random.uniform()
            return False
        return original(self)

    monkeypatch.setattr(DSafeCarRacing, "_create_track", flaky)
    a, b = DSafeCarRacing(), DSafeCarRacing()
    a.reset(seed=7)
    b.reset(seed=7)
    np.testing.assert_array_equal(a.track_centerline, b.track_centerline)
    assert a.track_centerline.shape != expected.shape or not np.array_equal(a.track_centerline, expected)
    monkeypatch.setattr(DSafeCarRacing, "_create_track", lambda self: False)
    with pytest.raises(RuntimeError, match="failed to generate"):
        DSafeCarRacing().reset(seed=7)


def test_focused_render_has_a_constant_size_even_at_the_map_edge():
    env = make(render_mode="rgb_array")
    env.reset(seed=0)
    env.unwrapped.render_focus = 45.0
    shapes = set()
    for _ in range(40):
        env.step(np.array([0.0, 1.0], np.float32))  # straight off the road towards the map's edge
        shapes.add(env.render().shape)
    assert shapes == {(360, 360, 3)}


def test_record_video_writes_an_mp4_of_an_episode(tmp_path):
    from gymnasium.wrappers import RecordVideo

    env = RecordVideo(gym.make("DSafeCarRacing-v0", render_mode="rgb_array", max_episode_steps=12), str(tmp_path),
                      episode_trigger=lambda e: True, disable_logger=True)
    env.reset(seed=0)
    for _ in range(12):
        *_, term, trunc, _ = env.step(np.array([0.0, 0.5], dtype=np.float32))
        if term or trunc:
            break
    env.close()
    videos = list(tmp_path.glob("*.mp4"))
    assert len(videos) == 1 and videos[0].stat().st_size > 1000


def test_a_benchmark_frame_carries_the_phase_and_both_commands():
    from dsafe_agents.evaluation.plots import CAPTION_LINE_PX, caption_frame

    frame = np.full((60, 80, 3), 40, np.uint8)
    info = {"assist": {"phase": "human", "rho": 0.0, "risk": 0.0, "active": False},
            "human_action": np.array([0.1, 0.5]), "executed_action": np.array([0.1, 0.5])}
    human = caption_frame(frame, info)
    assisting = caption_frame(frame, {**info, "assist": {**info["assist"], "phase": "handover", "active": True,
                                                          "rho": 0.4}})
    strip = human.shape[0] - 60
    assert strip >= 3 * CAPTION_LINE_PX and human.shape[1] == 80
    np.testing.assert_array_equal(human[strip:], frame)  # the frame itself is untouched below the caption
    assert (human[:strip] != assisting[:strip]).any()  # the phase and rho are written into the caption
