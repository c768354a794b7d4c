"""Handover metrics (Sec. IV-A, Eq. 15-16) on a hand-made trace."""

import numpy as np
import pytest

from dsafe_agents.evaluation.metrics import fidelity, handover_outcome, handover_window, jerk


def test_jerk_and_fidelity_by_hand():
    a = np.array([[0.0, 0.0], [0.3, 0.4], [0.3, 0.4], [0.0, 0.0]])
    assert jerk(a) == pytest.approx((0.5 + 0.0 + 0.5) / 3)
    h = np.array([[0.0, 0.0], [0.0, 0.4], [0.3, 0.0], [0.0, 1.0]])
    assert fidelity(a, h) == pytest.approx(-(0.0 + 0.3 + 0.4 + 1.0) / 4)
    with pytest.raises(ValueError):
        jerk(a[:1])
    with pytest.raises(ValueError):
        fidelity(a, h[:2])


def _trace():
    #        step: 0    1    2    3    4    5    6    7
    triggered = [0, 0, 1, 0, 0, 0, 0, 0]
    rho = [0, 0, 0.3, 0.3, 0.65, 0.65, 1.0, 1.0]
    sdf = [3.0, 2.0, 1.0, 0.5, 0.4, 0.8, 1.2, -1.0]  # unsafe only after the window
    collision = [0] * 8
    executed = np.array([[0.0, 0.5]] * 2 + [[0.2, 0.5], [0.4, 0.5], [0.4, 0.3], [0.4, 0.3], [0.2, 0.3], [0.0, 0.3]])
    human = np.array([[0.0, 0.5]] * 8)
    return triggered, rho, sdf, collision, executed, human


def test_window_from_trigger_to_full_takeover():
    tr, rho, *_ = _trace()
    assert handover_window(tr, rho) == (2, 6)
    assert handover_window([0, 0, 0], [0, 0, 0]) is None
    assert handover_window([0, 1, 0], [0, 0.3, 0.5]) == (1, 2)  # episode ended before rho = 1
    assert handover_window([0, 1, 0, 0, 0, 0], [0, 1, 1, 1, 1, 1], min_length=3) == (1, 3)  # hard switch


def test_outcome_of_a_hand_made_trace():
    tr, rho, sdf, col, ex, hu = _trace()
    out = handover_outcome(tr, rho, sdf, col, ex, hu)
    assert out.success and out.failure is None and out.length == 5
    window = ex[2:7]
    lead = ex[1:7]  # jerk includes the step into the window
    assert out.jerk == pytest.approx(np.mean(np.linalg.norm(np.diff(lead, axis=0), axis=1)))
    assert out.fidelity == pytest.approx(-np.mean(np.linalg.norm(window - hu[2:7], axis=1)))
    sdf2 = list(sdf)
    sdf2[4] = -0.1
    assert handover_outcome(tr, rho, sdf2, col, ex, hu).failure == "off_road"
    col2 = list(col)
    col2[5] = 1
    assert handover_outcome(tr, rho, sdf2, col2, ex, hu).failure == "collision"
    assert handover_outcome([0] * 8, rho, sdf, col, ex, hu) is None


def test_a_hard_switch_is_scored_over_the_nominal_window_with_its_jump():
    triggered = [0, 0, 1, 0, 0, 0]
    rho = [0, 0, 1.0, 1.0, 1.0, 1.0]
    sdf = [1.0, 1.0, 1.0, 1.0, -0.5, 1.0]
    ex = np.array([[0.0, 0.5], [0.0, 0.5], [0.8, -0.4], [0.8, -0.4], [0.8, -0.4], [0.8, -0.4]])
    out = handover_outcome(triggered, rho, sdf, [0] * 6, ex, np.zeros((6, 2)), min_length=3)
    assert (out.start, out.end) == (2, 4) and out.failure == "off_road"  # V <= 0 at step 4, inside the window
    assert out.jerk == pytest.approx(np.linalg.norm([0.8, -0.9]) / 3)
    # the paper's window as written (min_length 1): the switch step alone, so the jump is all of its jerk
    lit = handover_outcome(triggered, rho, sdf, [0] * 6, ex, np.zeros((6, 2)), min_length=1)
    assert (lit.start, lit.end) == (2, 2) and lit.success
    assert lit.jerk == pytest.approx(np.linalg.norm([0.8, -0.9]))
    assert lit.fidelity == pytest.approx(-np.linalg.norm([0.8, -0.4]))
