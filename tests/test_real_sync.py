"""Synchronising 100 Hz poses with 10 Hz actions (paper Sec. III-A/C): jitter, drops, reordering, wrap-around."""

import numpy as np
import pytest

from dsafe_env.real.sync import (
    StreamSynchronizer,
    SyncConfig,
    interpolate_poses,
    stack_samples,
    synchronize,
)

OMEGA, RADIUS = 0.8, 10.0  # a circle driven at 8 units/s: the heading wraps around every 7.9 s


def circle(t: np.ndarray) -> np.ndarray:
    th = OMEGA * t + np.pi / 2
    return np.stack([RADIUS * np.cos(OMEGA * t), RADIUS * np.sin(OMEGA * t), (th + np.pi) % (2 * np.pi) - np.pi], -1)


def circle_velocity(t: np.ndarray) -> np.ndarray:
    return np.stack([-RADIUS * OMEGA * np.sin(OMEGA * t), RADIUS * OMEGA * np.cos(OMEGA * t)], -1)


def streams(seed: int, seconds: float = 12.0, drop: float = 0.05, jitter: float = 0.002):
    rng = np.random.default_rng(seed)
    pose_t = np.arange(0.0, seconds, 0.01) + rng.uniform(-jitter, jitter, int(round(seconds / 0.01)))
    keep = rng.random(len(pose_t)) > drop
    keep[(pose_t > 4.0) & (pose_t < 4.3)] = False  # a mocap outage
    pose_t = pose_t[keep]
    action_t = np.arange(0.05, seconds - 0.1, 0.1) + rng.uniform(-0.01, 0.01, len(np.arange(0.05, seconds - 0.1, 0.1)))
    actions = rng.uniform(-1, 1, (len(action_t), 2))
    return pose_t, circle(pose_t), action_t, actions


def test_poses_and_velocities_on_jittered_streams_with_drops():
    pose_t, poses, action_t, actions = streams(0)
    samples, stats = synchronize(pose_t, poses, action_t, actions)
    out = stack_samples(samples)
    assert out["state"].shape == (len(samples), 5) and out["action"].dtype == np.float32
    # exactly the actions inside the outage (plus the velocity half-window) are unmatched
    h, gap = SyncConfig().velocity_window, SyncConfig().max_gap
    in_outage = (action_t > 4.0 - h - gap) & (action_t < 4.3 + h + gap)
    assert 1 <= stats.actions_unmatched <= in_outage.sum()
    assert not np.any((out["t"] > 4.0 + h) & (out["t"] < 4.3 - h))
    assert stats.tuples_emitted == len(samples) == len(action_t) - stats.actions_unmatched
    truth = circle(out["t"])
    assert np.abs(out["pose"][:, :2] - truth[:, :2]).max() < 0.01  # chord error of 10 ms interpolation
    dth = (out["pose"][:, 2] - truth[:, 2] + np.pi) % (2 * np.pi) - np.pi
    assert np.abs(dth).max() < 1e-3
    assert np.abs(out["velocity"][:, :2] - circle_velocity(out["t"])).max() < 0.05
    assert np.abs(out["velocity"][:, 2] - OMEGA).max() < 1e-3  # yaw rate across the +-pi wrap
    # each action is paired with its own command
    matched = np.isin(action_t, out["t"])
    np.testing.assert_array_equal(out["action"], actions[matched].astype(np.float32))


def test_reordered_within_window_equals_in_order():
    pose_t, poses, action_t, actions = streams(1, drop=0.0)
    ref, ref_stats = synchronize(pose_t, poses, action_t, actions)
    rng = np.random.default_rng(5)
    order = np.arange(len(pose_t))
    swaps = rng.choice(len(order) - 3, 40, replace=False)
    for k in swaps:  # each swapped pose arrives up to 30 ms late
        order[k], order[k + 3] = order[k + 3], order[k]
    aorder = np.arange(len(action_t))
    aorder[10], aorder[11] = aorder[11], aorder[10]
    got, stats = synchronize(pose_t[order], poses[order], action_t[aorder], actions[aorder])
    assert stats.poses_reordered > 0 and stats.actions_reordered == 1
    assert stats.poses_dropped_late == 0
    np.testing.assert_array_equal(stack_samples(got)["t"], stack_samples(ref)["t"])
    np.testing.assert_allclose(stack_samples(got)["pose"], stack_samples(ref)["pose"])


def test_late_duplicate_and_invalid_messages_are_dropped_and_counted():
    sync = StreamSynchronizer()
    t = np.arange(0.0, 1.0, 0.01)
    for ti in t:
        sync.add_pose(ti, [ti, 0.0, 0.0])
    sync.add_pose(0.5, [99.0, 99.0, 0.0])  # 0.49 s late: would corrupt the poses near 0.5
    sync.add_pose(0.99, [0.99, 0.0, 0.0])  # duplicate stamp
    sync.add_pose(1.0, [np.nan, 0.0, 0.0])
    sync.add_action(float("inf"), [0.0, 0.0])
    out = sync.add_action(0.505, [0.1, 0.2])
    assert len(out) == 1  # every pose it needs (up to 0.535) is older than newest - reorder_window: at once
    for ti in np.arange(1.0, 1.2, 0.01):
        out += sync.add_pose(ti, [ti, 0.0, 0.0])
    out += sync.add_action(0.45, [0.0, 0.0])  # older than an emitted action
    s = sync.stats
    assert (s.poses_dropped_late, s.poses_duplicate, s.poses_invalid) == (1, 1, 1)
    assert (s.actions_invalid, s.actions_dropped_late) == (1, 1)
    assert len(out) == 1
    np.testing.assert_allclose(out[0].pose, [0.505, 0.0, 0.0], atol=1e-12)
    np.testing.assert_allclose(out[0].velocity, [1.0, 0.0, 0.0], atol=1e-9)
    total = s.poses_received - s.poses_dropped_late - s.poses_duplicate - s.poses_invalid
    assert total == len(t) + 20


def test_emission_waits_for_final_poses_and_flush():
    cfg = SyncConfig(reorder_window=0.05, velocity_window=0.03)
    sync = StreamSynchronizer(cfg)
    for ti in np.arange(0.0, 0.5, 0.01):
        sync.add_pose(ti, [ti, 0.0, 0.0])
    # needs the poses up to 0.45 (t + h), final once 0.05 s older than the newest (0.49)
    assert sync.add_action(0.42, [0.0, 0.0]) == []
    assert sync.pending == 1
    assert sync.add_pose(0.495, [0.495, 0, 0]) == [] and sync.pending == 1
    assert len(sync.add_pose(0.505, [0.505, 0, 0])) == 1
    sync.add_action(0.52, [0.0, 0.0])
    assert sync.pending == 1
    assert sync.flush() == [] and sync.stats.actions_unmatched == 1  # no pose after 0.55: unmatched
    assert sync.pending == 0


def test_angle_wrap_interpolation_and_nearest_mode():
    pose_t = np.array([0.0, 0.01, 0.02, 0.03, 0.04, 0.05, 0.06])
    th = np.pi - 0.05 + 0.02 * np.arange(7)
    poses = np.stack([np.zeros(7), np.zeros(7), (th + np.pi) % (2 * np.pi) - np.pi], -1)
    p, ok = interpolate_poses(pose_t, poses, np.array([0.025]), max_gap=0.05)
    assert ok[0] and abs(abs(p[0, 2]) - np.pi) < 1e-9  # halfway between pi-0.01 and -pi+0.01 is +-pi, not 0
    near, _ = synchronize(pose_t, poses, [0.032], [[0, 0]], SyncConfig(mode="nearest", velocity_window=0.02))
    np.testing.assert_array_equal(near[0].pose, poses[3])
    assert abs(near[0].velocity[2] - 2.0) < 1e-9  # 0.02 rad per 10 ms, across the wrap
    far, stats = synchronize(pose_t, poses, [0.032], [[0, 0]],
                             SyncConfig(mode="nearest", max_offset=0.001, velocity_window=0.02))
    assert far == [] and stats.actions_unmatched == 1


def test_image_fn_and_off_map_poses():
    def image_fn(pose):
        if pose[0] > 0.5:
            raise ValueError("off the photograph")
        return np.full((96, 96, 3), int(pose[0] * 100), dtype=np.uint8)

    t = np.arange(0.0, 1.0, 0.01)
    poses = np.stack([t, 0 * t, 0 * t], -1)
    samples, stats = synchronize(t, poses, [0.2, 0.4, 0.7], [[0, 0]] * 3, image_fn=image_fn)
    assert len(samples) == 2 and stats.actions_off_map == 1
    out = stack_samples(samples)
    assert out["image"].shape == (2, 96, 96, 3) and out["image"][1, 0, 0, 0] == 40


def test_bad_config_and_shapes():
    with pytest.raises(ValueError, match="mode"):
        SyncConfig(mode="spline")
    with pytest.raises(ValueError, match="max_gap"):
        SyncConfig(max_gap=0)
    sync = StreamSynchronizer()
    with pytest.raises(ValueError, match="pose must be"):
        sync.add_pose(0.0, [1.0, 2.0])
    with pytest.raises(ValueError, match="action must be"):
        sync.add_action(0.0, [1.0])
    with pytest.raises(ValueError, match="equal lengths"):
        synchronize([0.0], np.zeros((2, 3)), [], np.zeros((0, 2)))


def test_actions_older_than_the_latency_bound_are_dropped():
    sync = StreamSynchronizer(SyncConfig(max_action_latency=0.5))
    for ti in np.arange(0.0, 2.0, 0.01):
        sync.add_pose(ti, [ti, 0.0, 0.0])
    assert sync.add_action(1.2, [0.0, 0.0]) == [] and sync.stats.actions_dropped_late == 1
    assert sync.buffered_poses < 100  # the pose buffer stays bounded without actions
    assert len(sync.add_action(1.7, [0.0, 0.0])) == 1
