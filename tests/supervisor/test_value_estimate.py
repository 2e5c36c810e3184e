"""The data-driven estimate: threshold calibration on hand-built values, and its margin."""

from __future__ import annotations

import numpy as np
import pytest

from supervisor.value_estimate import ValueEstimate, calibrate_threshold


def test_threshold_is_the_lowest_value_with_the_asked_precision_above_it() -> None:
    values = np.array([-1.0, -2.0, -3.0, -4.0, -5.0, -6.0, -7.0, -8.0])
    recovered = np.array([1, 1, 1, 0, 1, 1, 0, 0], bool)
    # Top k precisions: 1, 1, 1, .75, .8, .833, .714, .625: the lowest cut with >= 0.8 is -6.
    cal = calibrate_threshold(values, recovered, precision=0.8, min_inside=1)
    assert cal.threshold == -6.0
    assert cal.precision == pytest.approx(5 / 6)
    assert cal.inside == pytest.approx(6 / 8)
    assert cal.missed == 0.0
    strict = calibrate_threshold(values, recovered, precision=1.0, min_inside=1)
    assert strict.threshold == -3.0
    assert strict.missed == pytest.approx(2 / 5)  # recovered states at -5 and -6 lie outside


def test_ties_fall_on_one_side_of_the_threshold() -> None:
    values = np.array([-1.0, -2.0, -2.0, -3.0])
    recovered = np.array([1, 1, 0, 1], bool)
    # Cutting between the two -2 states (precision 1 above it) is impossible: the cut at -2
    # holds both (precision 2/3), the cut at -3 has 3/4; with 0.8 asked only -1 remains.
    cal = calibrate_threshold(values, recovered, precision=0.8, min_inside=1)
    assert cal.threshold == -1.0
    assert calibrate_threshold(values, recovered, precision=0.7, min_inside=1).threshold == -3.0


def test_no_qualifying_threshold_is_one_clear_error() -> None:
    with pytest.raises(ValueError, match="no value threshold"):
        calibrate_threshold(np.array([-1.0, -2.0]), np.array([False, True]), 0.9, 1)


class LinearValue:
    """Q^G(s, a) = -|s - g| - |a|: a value that falls with the distance to the goal."""

    def q(self, obs: np.ndarray, goal: np.ndarray, action: np.ndarray) -> np.ndarray:
        return -np.abs(obs - goal).sum(axis=1) - np.abs(action).sum(axis=1)


class StopGuide:
    def act(self, obs: np.ndarray, goal: np.ndarray) -> np.ndarray:
        return np.zeros((len(obs), 1), np.float32)


def test_margin_is_one_at_the_top_and_zero_on_the_threshold() -> None:
    est = ValueEstimate(LinearValue(), StopGuide(), threshold=-4.0)
    obs = np.array([[0.0], [2.0], [4.0], [6.0]])
    np.testing.assert_allclose(est.margin(obs, np.zeros((4, 1))), [1.0, 0.5, 0.0, -0.5])
    with pytest.raises(ValueError, match="must be below"):
        ValueEstimate(LinearValue(), StopGuide(), threshold=0.0)


def test_an_action_is_judged_by_q_g_of_that_action() -> None:
    """Q^G(s, a): doing ``a`` and then following the guide, against the same threshold."""
    est = ValueEstimate(LinearValue(), StopGuide(), threshold=-4.0)
    obs, goal = np.array([[2.0], [2.0], [1.0]]), np.zeros((3, 1))
    # -|2| - |0| = -2 (the guide's own action: the state's margin), -|2| - |2| = -4, -1 - 4.
    after = est.margin_after(obs, goal, np.array([[0.0], [2.0], [-4.0]]))
    np.testing.assert_allclose(after, [0.5, 0.0, -0.25])
    np.testing.assert_allclose(after[0], est.margin(obs[:1], goal[:1])[0])
