"""The looked-ahead estimate and the rule that judges actions, on numbers worked by hand.

The scalar plant ``x+ = 1.2 x + sat(u)``: under the guide ``u = -x`` it is ``x+ = 0.2 x``
for ``|x| <= 1`` and ``x+ = 1.2 x - sign(x)`` beyond, which brings ``x`` back exactly
while ``|x| < 5``. The level set is ``|x| <= 1`` (``V = x^2``, level 1), so the guide
reaches it from ``x = 2`` in two steps (2 -> 1.4 -> 0.68) and never from ``x = 6``.
"""

from __future__ import annotations

import casadi as ca
import numpy as np
import pytest

from supervisor.estimate import LevelSetEstimate
from supervisor.lyapunov import LyapunovSettings, ModelProblem, estimate_level_set
from supervisor.models import cartpole_problem
from supervisor.predicted import PredictedLevelSet, measure_predicted
from supervisor.takeover import GuideSupervisor, TakeoverRule


def scalar_problem() -> ModelProblem:
    x, a = ca.SX.sym("x", 1), ca.SX.sym("a", 1)
    sat = lambda u: ca.fmin(ca.fmax(u, -1.0), 1.0)  # noqa: E731
    return ModelProblem(
        closed_loop=ca.Function("loop", [x], [1.2 * x + sat(-x)]),
        simulate=lambda starts, steps: np.zeros((len(starts), steps + 1, 1)),  # unused here
        unsafe=lambda e: np.abs(e[..., 0]) > 10.0,
        safe_bounds=np.array([10.0]),
        sample_box=np.array([8.0]),
        goal_to_state=np.zeros((1, 1)),
        open_loop=ca.Function("open", [x, a], [1.2 * x + sat(a)]),
    )


UNIT = LevelSetEstimate(np.eye(1), 1.0, np.zeros((1, 1)))
GOAL = np.zeros((1, 1))


def predicted(horizon: int) -> PredictedLevelSet:
    return PredictedLevelSet.of(scalar_problem(), UNIT, horizon)


def test_the_margin_is_that_of_the_state_the_guide_reaches() -> None:
    # From 2: 1.4 after one step (outside), 0.68 after two (margin 1 - 0.68^2).
    assert predicted(1).margin(np.array([[2.0]]), GOAL)[0] == pytest.approx(1 - 1.4**2)
    assert predicted(2).margin(np.array([[2.0]]), GOAL)[0] == pytest.approx(1 - 0.68**2)
    # Inside the level set already: 0.5 -> 0.1 -> 0.02.
    assert predicted(2).margin(np.array([[0.5]]), GOAL)[0] == pytest.approx(1 - 0.02**2)
    # The level set alone calls 2 outside; looked ahead two steps, it is inside.
    assert (
        UNIT.margin(np.array([[2.0]]), GOAL)[0]
        < 0
        < predicted(2).margin(np.array([[2.0]]), GOAL)[0]
    )


def test_a_path_that_leaves_the_safe_box_is_outside_whatever_its_end() -> None:
    # From 6 the guide loses: 6.2, 6.44, ..., 5 + 1.2^k, past 10 at step 9.
    far = predicted(12).margin(np.array([[6.0]]), GOAL)[0]
    assert far < 0
    # 4.9 is recovered, but slowly: 4.88, 4.856, ... still outside the level set after 12.
    slow = predicted(12).margin(np.array([[4.9]]), GOAL)[0]
    x = 4.9
    for _ in range(12):
        x = 1.2 * x - 1.0
    assert slow == pytest.approx(1 - x**2)


def test_batched_margins_match_one_at_a_time() -> None:
    est = predicted(3)
    xs = np.array([[-4.0], [-1.5], [0.0], [0.9], [2.0], [6.0]])
    one_by_one = [est.margin(x[None], GOAL)[0] for x in xs]
    np.testing.assert_allclose(est.margin(xs, np.zeros((6, 1))), one_by_one)


def test_margin_after_an_action_is_the_margin_of_where_it_leads() -> None:
    est = predicted(2)
    # From 2, the action -1 leads to 1.4 and +1 to 3.4 (the action saturates at 1).
    after = est.margin_after(
        np.array([[2.0], [2.0], [2.0]]), np.zeros((3, 1)), np.array([[-1.0], [1.0], [3.0]])
    )
    expected = est.margin(np.array([[1.4], [3.4], [3.4]]), np.zeros((3, 1)))
    np.testing.assert_allclose(after, expected)
    assert est.margin_after(np.array([[2.0]]), GOAL, np.array([[-1.0]]))[0] == pytest.approx(
        expected[0]
    )


def test_the_rule_judging_actions_lets_through_what_the_guide_can_still_recover() -> None:
    class Guide:
        def act(self, obs: np.ndarray, goal: np.ndarray) -> np.ndarray:
            return np.clip(-obs, -1.0, 1.0).astype(np.float32)

    est = predicted(4)
    sup = GuideSupervisor(est, Guide(), TakeoverRule(0.1, 0.8, judge_action=True))
    # At 3 (outside the level set, yet recoverable), a push away leads to 4.6, from which
    # four guide steps reach only 4.52, 4.42, 4.31, 4.17: outside, so the guide takes over.
    d = sup.decide(np.array([3.0]), np.zeros(1), np.array([1.0], np.float32))
    assert d.guide_acted and d.takeover
    assert d.action[0] == pytest.approx(-1.0)
    assert d.margin == pytest.approx(
        est.margin_after(np.array([[3.0]]), GOAL, np.array([[1.0]]))[0]
    )
    # The guide holds control until the state's own margin reaches 0.8: at 2.6 it is
    # 2.6 -> 2.12 -> 1.544 -> 0.853 -> 0.171, margin 0.97: handed back, and the learner's
    # action judged on the same step: -0.5 leads to 2.62, recoverable with margin >= 0.1.
    d = sup.decide(np.array([2.6]), np.zeros(1), np.array([-0.5], np.float32))
    assert not d.guide_acted and d.action[0] == pytest.approx(-0.5)
    # A state deep inside with a gentle action: let through, no takeover.
    d = sup.decide(np.array([0.2]), np.zeros(1), np.array([0.3], np.float32))
    assert not d.guide_acted and not d.takeover


def test_judging_actions_needs_an_estimate_that_predicts_a_step() -> None:
    class Guide:
        def act(self, obs: np.ndarray, goal: np.ndarray) -> np.ndarray:
            return -obs

    with pytest.raises(ValueError, match="LevelSetEstimate cannot judge actions"):
        GuideSupervisor(UNIT, Guide(), TakeoverRule(0.1, 0.8, judge_action=True))


def test_a_horizon_below_one_step_is_refused() -> None:
    with pytest.raises(ValueError, match="horizon of 1 step or more"):
        predicted(0)


def test_cartpole_looked_ahead_estimate_holds_in_mujoco_and_covers_more() -> None:
    problem = cartpole_problem()
    small = LyapunovSettings(starts=4, check_samples=30, conservatism_samples=30)
    level_set, _ = estimate_level_set(problem, small)
    est = PredictedLevelSet.of(problem, level_set, 100)
    report = measure_predicted(problem, est, samples=150, horizon=250)
    # Inside means recovered in MuJoCo: never unsafe, and settled or inside the
    # certified level set at the end (the guide is slow; some are still converging),
    assert report["precision_converging"] == 1.0
    # and the lookahead holds many times the states the level set alone does.
    assert report["inside_in_box"] >= 5 * report["level_set_inside_in_box"]
    assert report["conservatism"] < 0.5 < report["level_set_conservatism"]
