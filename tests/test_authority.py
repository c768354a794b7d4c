"""The authority schedule's hand-back and its hysteresis in time (Sec. II-E)."""

import pytest

from dsafe_agents.controller.authority import AuthorityConfig, AuthoritySchedule


def drive(schedule, verdicts):
    """The phase after each replan of ``verdicts`` (True: the trigger fires; the score is 1 then, else 0)."""
    phases = []
    for fire in verdicts:
        schedule.update(fire, 1.0 if fire else 0.0)
        phases.append(schedule.phase)
    return phases


def test_a_take_right_after_a_hand_back_holds_the_car_longer_each_time():
    cfg = AuthorityConfig(rho_min=0.3, ramp_replans=1, release_threshold=0.1, release_time=0.5, handback="instant",
                          retake_backoff=2.0)
    sched = AuthoritySchedule(cfg, t_exec=1)
    first = drive(sched, [True] + [False] * 6)
    assert first[:5] == ["copilot"] * 5 and first[5] == "human"  # 0.5 s of calm: handed back
    again = drive(sched, [True] + [False] * 11)  # a re-take 0.1 s after the hand-back
    assert again[:10] == ["copilot"] * 10 and again[10] == "human" and sched.hold == 2.0  # twice the calm time
    drive(sched, [False] * 20)  # the human drives for 2 s
    later = drive(sched, [True] + [False] * 6)
    assert later[5] == "human" and sched.hold == 1.0  # a takeover long after the hand-back: the plain calm time


def test_without_backoff_every_hand_back_needs_the_same_calm_time():
    cfg = AuthorityConfig(rho_min=0.3, ramp_replans=1, release_threshold=0.1, release_time=0.5, handback="instant",
                          retake_backoff=1.0)
    sched = AuthoritySchedule(cfg, t_exec=1)
    assert drive(sched, [True] + [False] * 6)[5] == "human"
    assert drive(sched, [True] + [False] * 6)[5] == "human"


@pytest.mark.parametrize("bad", [0.5, 101.0, True])
def test_the_backoff_is_bounded_by_name(bad):
    with pytest.raises(ValueError, match="authority.retake_backoff"):
        AuthorityConfig(retake_backoff=bad)
