"""The learned surrogate of the recoverability check: its frame, its fit, its file and its place in the check."""

import numpy as np
import pytest
import torch
from test_guidance import straight_road

from dsafe_agents.data.manoeuvres import ManoeuvreDrives, collect_manoeuvre_drives
from dsafe_agents.learned_surrogate import (
    OUTPUT_SCALE,
    LearnedSurrogate,
    LearnedSurrogateFit,
    fit_learned_surrogate,
    transitions,
    yaw_rate,
)
from dsafe_agents.recovery import steps_to_unrecoverable
from dsafe_agents.risk import MarginConfig, ReplanContext
from dsafe_agents.surrogate import BicycleModel
from dsafe_agents.trigger import RecoverySettings, Situation, TriggerConfig
from dsafe_env.kinematics import BicycleParams, bicycle_rollout

STEERS, LONGS = (-1.0, 0.0, 1.0), (-1.0, 0.0)


class FlatRoad:
    """A certificate that is 2 units everywhere: the model's input then does not depend on where the car is."""

    def value(self, p):
        return np.full(np.shape(p)[:-1], 2.0)


def bicycle_drives(n_drives=6, steps=80, seed=0):
    """Drives of the kinematic bicycle under random commands, recorded as :class:`ManoeuvreDrives`."""
    rng = np.random.default_rng(seed)
    p, states, actions = BicycleParams(), [], []
    for _ in range(n_drives):
        q = np.array([rng.uniform(-50, 50), rng.uniform(-50, 50), rng.uniform(-3, 3), rng.uniform(5, 30), 0.0])
        acts = np.repeat(rng.uniform(-1, 1, (steps // 10, 1, 2)), 10, axis=1).reshape(steps, 2)
        qs = np.concatenate([q[None], bicycle_rollout(q, acts, p)])[:-1]
        states.append(np.stack([qs[:, 0], qs[:, 1], qs[:, 2], qs[:, 3] * np.cos(qs[:, 2]),
                                qs[:, 3] * np.sin(qs[:, 2])], axis=-1))
        actions.append(acts)
    n = n_drives * steps
    return ManoeuvreDrives(np.concatenate(states), np.concatenate(actions).astype(np.float32), np.full(n, 2.0),
                           np.zeros(n, bool), np.arange(1, n_drives + 1) * steps, np.arange(n_drives))


def test_the_rollout_is_the_same_in_any_frame_of_the_world():
    torch.manual_seed(0)
    model, road = LearnedSurrogate(16), FlatRoad()
    state = np.array([3.0, -2.0, 0.4, 15.0, 2.0])
    plan = np.tile([[0.3, -0.5]], (6, 1))
    a = 1.1  # turn the world by a and shift it
    rot = np.array([[np.cos(a), -np.sin(a)], [np.sin(a), np.cos(a)]])
    moved = np.r_[rot @ state[:2] + [10.0, 5.0], state[2] + a, rot @ state[3:5]]
    p1 = model.rollout(state, plan, [0.0, 0.2], certificate=road, yaw_rate=0.3)
    p2 = model.rollout(moved, plan, [0.0, 0.2], certificate=road, yaw_rate=0.3)
    np.testing.assert_allclose(p1[:, :2] @ rot.T + [10.0, 5.0], p2[:, :2], atol=1e-9)
    np.testing.assert_allclose(p1[:, 2] + a, p2[:, 2], atol=1e-9)
    batch = model.rollout(np.stack([state, moved]), plan[None], None, certificate=road, yaw_rate=np.array([0.3, 0.3]))
    assert batch.shape == (2, 6, 3)


def test_the_transitions_rebuild_the_recorded_steps():
    drives = bicycle_drives(n_drives=2, steps=30)
    x, y, drive = transitions(drives)
    assert len(x) == 2 * 29 and set(drive.tolist()) == {0, 1}  # no pair across the end of a drive
    t = np.flatnonzero(np.diff(drives.episode_ends[:1], prepend=0))[0]  # the first step of drive 0
    s, s1 = drives.states[t], drives.states[t + 1]
    dx, dy = y[0, 3] * OUTPUT_SCALE[3], y[0, 4] * OUTPUT_SCALE[4]
    c, sn = np.cos(s[2]), np.sin(s[2])
    np.testing.assert_allclose([s[0] + c * dx - sn * dy, s[1] + sn * dx + c * dy], s1[:2], atol=1e-9)
    assert yaw_rate(None, s) == 0.0 and yaw_rate(s, s1) == pytest.approx((s1[2] - s[2]) / 0.1)


def test_a_fit_learns_the_motion_of_the_drives_and_round_trips_through_its_file(tmp_path):
    drives = bicycle_drives()
    untrained = LearnedSurrogate(32)
    x, y, _ = transitions(drives)
    with torch.no_grad():
        before = float(((untrained(torch.as_tensor(x, dtype=torch.float32)) - torch.as_tensor(y)) ** 2).mean())
    model, report = fit_learned_surrogate(drives, LearnedSurrogateFit(hidden=32, iterations=600, val_fraction=0.34))
    assert report["val_loss"] < before / 20 and len(report["held_out_drives"]) == 2
    s0, plan = drives.states[0], drives.actions[:10]
    pred = model.rollout(s0, plan, None, certificate=FlatRoad())
    assert np.linalg.norm(pred[2, :2] - drives.states[3, :2]) < 1.0  # three steps ahead, within a unit
    model.save(tmp_path / "s.pt", report)
    again = LearnedSurrogate.load(tmp_path / "s.pt")
    np.testing.assert_allclose(again.rollout(s0, plan, None, certificate=FlatRoad()), pred)
    assert LearnedSurrogate.named(str(tmp_path / "s.pt")) is LearnedSurrogate.named(str(tmp_path / "s.pt"))
    torch.save({"kind": "other"}, tmp_path / "bad.pt")
    with pytest.raises(ValueError, match="not a learned-surrogate file"):
        LearnedSurrogate.load(tmp_path / "bad.pt")
    with pytest.raises(FileNotFoundError, match="no_such.pt"):
        LearnedSurrogate.named("no_such.pt")


def test_the_check_rolls_its_manoeuvres_through_the_named_surrogate(tmp_path):
    torch.manual_seed(1)
    LearnedSurrogate(16).save(tmp_path / "s.pt")
    cert, dyn = straight_road(), BicycleModel()
    state, prev = np.array([0.0, 2.0, 0.3, 20.0, 0.0]), np.array([0.0, 2.0, 0.29, 20.0, 0.0])
    rec = RecoverySettings(lookahead=3, surrogate=str(tmp_path / "s.pt"), steers=STEERS, longitudinals=LONGS)
    margin = MarginConfig(clearance=0.5)
    trig = TriggerConfig(kind="recoverability", auto=True, recovery=rec).build(margin)
    context = ReplanContext(state, cert, dyn, check=rec.check_dynamics(dyn, cert, state, prev))
    result = trig.assess(Situation(0, context, np.array([0.0, 0.5])))
    bound = LearnedSurrogate.named(rec.surrogate).bind(cert, yaw_rate(prev, state))
    held = steps_to_unrecoverable(cert, bound, state, [0.0, 0.5], rec.manoeuvres(), max_held=3, margin=margin,
                                  substeps=rec.substeps, pull_away=rec.pull_away, steer_rate=rec.steer_rate)[0]
    assert result.fire == (held >= 0)
    assert rec.check_dynamics(dyn, cert, state, prev).model is bound.model
    assert RecoverySettings(surrogate=None).check_dynamics(dyn, cert, state, prev) is dyn
    with pytest.raises(ValueError, match="trigger.recovery.surrogate"):
        RecoverySettings(surrogate="")
    with pytest.raises(FileNotFoundError):
        TriggerConfig(kind="recoverability", recovery=RecoverySettings(surrogate="missing.pt")).build()


def test_manoeuvre_drives_record_every_step_and_mark_the_manoeuvres():
    family = np.tile(np.array([[[0.0, -1.0]], [[0.5, 0.0]]]), (1, 5, 1))
    drives = collect_manoeuvre_drives(["expert"], [3000], steps=120, family=family, seed=0)
    n = len(drives)
    assert drives.states.shape == (n, 5) and drives.actions.shape == (n, 2) and drives.sdf.shape == (n,)
    assert drives.episode_ends.tolist() == [n] and drives.seeds.tolist() == [3000]
    starts = np.flatnonzero(drives.manoeuvre_start)
    assert len(starts) >= 1
    for t in starts[starts + 5 <= n]:
        assert any(np.allclose(drives.actions[t:t + 5], m) for m in family)  # the whole manoeuvre, as drawn
    with pytest.raises(ValueError, match="steps"):
        collect_manoeuvre_drives(["expert"], [3000], steps=0, family=family)
