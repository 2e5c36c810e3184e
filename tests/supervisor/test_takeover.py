"""The takeover rule: hysteresis transitions and decisions on hand-built states."""

from __future__ import annotations

import numpy as np
import pytest

from supervisor.estimate import LevelSetEstimate
from supervisor.takeover import GuideSupervisor, TakeoverRule

RULE = TakeoverRule(takeover_margin=0.2, release_margin=0.5)


@pytest.mark.parametrize(
    ("was_in_control", "margin", "in_control"),
    [
        (False, 0.9, False),  # deep inside: the learner keeps control
        (False, 0.3, False),  # between the margins: nothing changes hands
        (False, 0.19, True),  # below the takeover margin: the guide takes over
        (False, -0.5, True),  # outside the estimate altogether
        (True, 0.19, True),
        (True, 0.3, True),  # between the margins: the guide keeps control
        (True, 0.49, True),
        (True, 0.5, False),  # back at the release margin: handed back
        (True, 0.9, False),
    ],
)
def test_hysteresis_transitions(was_in_control: bool, margin: float, in_control: bool) -> None:
    assert RULE.guide_in_control(was_in_control, margin) is in_control


def test_margins_must_leave_a_gap() -> None:
    with pytest.raises(ValueError, match="takeover_margin < release_margin"):
        TakeoverRule(takeover_margin=0.5, release_margin=0.5)


class ConstantGuide:
    def act(self, obs: np.ndarray, goal: np.ndarray) -> np.ndarray:
        return np.full((len(obs), 1), -0.7, np.float32)


def unit_disc() -> LevelSetEstimate:
    """V(e) = |e|^2 on a 2-D state, level 1; the goal asks for its first coordinate."""
    return LevelSetEstimate(np.eye(2), 1.0, np.array([[1.0, 0.0]]))


def test_level_set_margin_on_hand_built_states() -> None:
    est = unit_disc()
    obs = np.array([[2.0, 0.0], [2.5, 0.5], [3.0, 0.0], [2.0, 2.0]])
    goal = np.full((4, 1), 2.0)
    np.testing.assert_allclose(est.margin(obs, goal), [1.0, 0.5, 0.0, -3.0])


def test_wrapped_dimensions_measure_the_short_way_round() -> None:
    est = LevelSetEstimate(np.eye(2), 1.0, np.zeros((1, 2)), wrap_dims=(1,))
    near_pi = np.array([[0.0, 2 * np.pi - 0.1]])
    np.testing.assert_allclose(est.margin(near_pi, np.zeros((1, 1))), [1.0 - 0.01])


def test_supervisor_decisions_along_a_hand_built_path() -> None:
    sup = GuideSupervisor(unit_disc(), ConstantGuide(), RULE)
    goal = np.zeros(1)
    proposed = np.array([0.4], np.float32)
    # Radii 0.1 ... : margins 0.99, 0.36, 0.19 (takeover), 0.36 (held), 0.51 (released).
    path = [0.1, 0.8, 0.9, 0.8, 0.7, 0.1]
    decisions = [sup.decide(np.array([r, 0.0]), goal, proposed) for r in path]
    assert [d.guide_acted for d in decisions] == [False, False, True, True, False, False]
    assert [d.takeover for d in decisions] == [False, False, True, False, False, False]
    np.testing.assert_allclose([d.margin for d in decisions], [1 - r**2 for r in path])
    assert decisions[2].action[0] == pytest.approx(-0.7)  # the guide's action replaced it
    assert decisions[4].action[0] == pytest.approx(0.4)  # the learner's own, let through
    sup.decide(np.array([0.95, 0.0]), goal, proposed)
    assert sup.guide_in_control
    sup.reset()
    assert not sup.guide_in_control  # a new episode starts with the learner in control
