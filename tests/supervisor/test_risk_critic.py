"""The risk critic: its target on hand-built transitions, the takeover and release decisions
on hand-built risk values, the choice of eps, its arrays, and what a fit learns."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from agent.config import ConfigError, TrainConfig
from agent.episode import Episode
from supervisor.estimators.risk import check_risk_arrays
from supervisor.risk_critic import (
    RiskEstimate,
    RiskNet,
    Transitions,
    choose_eps,
    held_out_pairs,
    measure_threshold,
    risk_target,
)
from supervisor.risk_fit import OnlineRisk, RiskBuffer, RiskSettings, fit_risk
from supervisor.takeover import GuideSupervisor, TakeoverRule


def episode(unsafe: list[bool], terminated: bool, episode_id: int = 0) -> Episode:
    """A 1-d episode whose observation is the step index, one action per step."""
    t = len(unsafe)
    return Episode(
        episode_id=episode_id,
        policy_version=0,
        obs=np.arange(t + 1, dtype=np.float32)[:, None],
        achieved_goal=np.zeros((t + 1, 0), np.float32),
        desired_goal=np.zeros((t, 0), np.float32),
        actions=np.zeros((t, 1), np.float32),
        rewards=np.zeros(t, np.float32),
        terminated=terminated,
        success=0.0,
        unsafe=np.array(unsafe, bool),
    )


GAMMA = 0.9


def test_the_target_is_certain_at_a_violation_zero_at_a_safe_end_and_bootstraps_a_time_limit():
    violation = episode([False, True, True], terminated=False)  # unsafe at step 1, stays so
    safe_end = episode([False, False], terminated=True)  # reaches a true terminal state
    time_limit = episode([False, False], terminated=False)  # cut by the time limit
    t = Transitions.of_episodes([violation, safe_end, time_limit])
    np.testing.assert_array_equal(t.cost, [0, 1, 1, 0, 0, 0, 0])
    np.testing.assert_array_equal(t.terminal, [0, 0, 0, 0, 1, 0, 0])
    np.testing.assert_array_equal(t.next_obs[:, 0], [1, 2, 3, 1, 2, 1, 2])
    next_risk = np.full(7, 0.5, np.float32)
    y = risk_target(next_risk, t.cost, t.terminal, GAMMA)
    # A violation is certain risk, whatever follows; a safe terminal step adds none; every
    # other step, the time-limit end included, is gamma times the risk that follows.
    np.testing.assert_allclose(y, [0.45, 1, 1, 0.45, 0, 0.45, 0.45])
    # The same function on torch tensors (the fit's path) gives the same numbers.
    as_torch = risk_target(*(torch.from_numpy(a) for a in (next_risk, t.cost, t.terminal)), GAMMA)
    np.testing.assert_allclose(as_torch.numpy(), y)


def logit(p: float) -> float:
    return float(np.log(p / (1 - p)))


def hand_built_net(second_head_offset: float = -1.0) -> RiskNet:
    """``Q_risk(s, a) = max(sigmoid(s + a), sigmoid(s + a + offset))`` on a 1-d state, no
    goal, a 1-d action: the risk of any (s, a) is set by choosing s + a."""
    w = np.ones((2, 2, 1))
    b = np.array([0.0, second_head_offset]).reshape(2, 1, 1)
    return RiskNet(np.zeros(2), np.ones(2), (w,), (b,))


class StillGuide:
    """A guide whose action is always 0: the guide's risk at s is sigmoid(s)."""

    def act(self, obs: np.ndarray, goal: np.ndarray) -> np.ndarray:
        return np.zeros((len(obs), 1), np.float32)


def step(sup: GuideSupervisor, guide_risk: float, proposed_risk: float):
    s = logit(guide_risk)
    return sup.decide(np.array([s]), np.zeros(0), np.array([logit(proposed_risk) - s]))


def test_the_guide_takes_over_above_eps_and_hands_back_with_hysteresis():
    eps = 0.5
    estimate = RiskEstimate(hand_built_net(), StillGuide(), eps)
    # Takeover at margin 0: Q_risk > eps; release at margin 0.8: the guide's own risk at
    # most 0.2 eps.
    sup = GuideSupervisor(estimate, StillGuide(), TakeoverRule(0.0, 0.8, judge_action=True))
    d = step(sup, guide_risk=0.05, proposed_risk=0.4)
    assert not d.guide_acted and d.margin == pytest.approx(1 - 0.4 / eps)
    np.testing.assert_allclose(d.action, [logit(0.4) - logit(0.05)])
    d = step(sup, guide_risk=0.05, proposed_risk=0.6)
    assert d.guide_acted and d.takeover and d.margin == pytest.approx(1 - 0.6 / eps)
    np.testing.assert_array_equal(d.action, [0.0])  # the guide's
    # In control, the guide keeps it while its own risk is above 0.2 eps, whatever the
    # learner proposes.
    d = step(sup, guide_risk=0.3, proposed_risk=0.01)
    assert d.guide_acted and not d.takeover and d.margin == pytest.approx(1 - 0.3 / eps)
    # It hands back once its risk is low, and the learner's action of that step is judged.
    d = step(sup, guide_risk=0.09, proposed_risk=0.2)
    assert not d.guide_acted and d.margin == pytest.approx(1 - 0.2 / eps)
    d = step(sup, guide_risk=0.05, proposed_risk=0.7)
    assert d.guide_acted and d.takeover
    # Released on the state but the action is too risky: the guide keeps control, and it
    # is no new takeover.
    d = step(sup, guide_risk=0.05, proposed_risk=0.55)
    assert d.guide_acted and not d.takeover
    sup.reset()
    assert not step(sup, guide_risk=0.3, proposed_risk=0.4).guide_acted


class CountingGuide(StillGuide):
    def __init__(self) -> None:
        self.calls = 0

    def act(self, obs: np.ndarray, goal: np.ndarray) -> np.ndarray:
        self.calls += 1
        return super().act(obs, goal)


def test_a_guide_in_control_is_asked_for_its_action_once_a_step():
    guide = CountingGuide()
    sup = GuideSupervisor(
        RiskEstimate(hand_built_net(), guide, 0.5), guide, TakeoverRule(0.0, 0.8, judge_action=True)
    )
    d = step(sup, guide_risk=0.05, proposed_risk=0.6)  # takeover: judged the learner's action
    assert d.takeover and guide.calls == 1
    for n in (2, 3):  # in control: the margin's guide action is the one acted on
        d = step(sup, guide_risk=0.3, proposed_risk=0.01)
        assert d.guide_acted and not d.takeover and guide.calls == n
        np.testing.assert_array_equal(d.action, [0.0])
    d = step(sup, guide_risk=0.05, proposed_risk=0.55)  # released, then the action refused
    assert d.guide_acted and guide.calls == 4
    d = step(sup, guide_risk=0.05, proposed_risk=0.2)  # handed back: no guide action needed
    assert not d.guide_acted and guide.calls == 5


def test_the_risk_is_the_larger_of_the_two_heads():
    s, a = np.array([[0.0]]), np.array([[logit(0.3)]])
    assert RiskNet.risk(hand_built_net(-1.0), s, np.zeros((1, 0)), a)[0] == pytest.approx(0.3)
    higher = hand_built_net(logit(0.8) - logit(0.3))
    assert higher.risk(s, np.zeros((1, 0)), a)[0] == pytest.approx(0.8)
    heads = higher.heads(s, np.zeros((1, 0)), a)[:, 0]
    np.testing.assert_allclose(heads, [0.3, 0.8])


def test_eps_has_the_best_f_score_or_the_recall_asked_for():
    risk = np.array([0.05, 0.1, 0.2, 0.3, 0.6, 0.8, 0.9])
    violation = np.array([0, 0, 0, 1, 0, 1, 1], bool)
    best = choose_eps(risk, violation, recall=None)
    # Above 0.2 every violation is flagged and one safe pair with them: F 6/7.
    assert 0.2 < best.eps < 0.3
    assert best.recall == 1.0 and best.precision == pytest.approx(0.75)
    assert best.f_score == pytest.approx(2 * 0.75 / 1.75)
    assert best.flagged == pytest.approx(4 / 7) and best.positives == pytest.approx(3 / 7)
    # Two of three violations: the most permissive eps that still flags them.
    two_thirds = choose_eps(risk, violation, recall=0.6)
    assert 0.6 < two_thirds.eps < 0.8 and two_thirds.recall == pytest.approx(2 / 3)
    assert measure_threshold(risk, violation, two_thirds.eps) == two_thirds
    with pytest.raises(ValueError, match="none of the 7 held-out pairs was a violation"):
        choose_eps(risk, np.zeros(7, bool), None)


def test_held_out_pairs_run_from_the_last_perturbed_action_to_the_first_violation():
    fell = episode([False, False, False, True, True, False], terminated=False)
    safe = episode([False] * 5, terminated=False, episode_id=1)
    pairs, violation = held_out_pairs([fell, safe], guide_from=[2, 0])
    # fell: from step 1 (the last perturbed action) to step 3 (its first violation);
    # safe: the guide acted throughout, every step counts.
    np.testing.assert_array_equal(pairs.obs[:, 0], [1, 2, 3, 0, 1, 2, 3, 4])
    np.testing.assert_array_equal(violation, [1, 1, 1, 0, 0, 0, 0, 0])


def test_a_risk_net_round_trips_through_its_arrays_and_bad_arrays_are_named():
    net = hand_built_net()
    again = RiskNet.from_arrays(net.to_arrays())
    x = np.linspace(-2, 2, 9)[:, None]
    np.testing.assert_array_equal(again.risk(x, np.zeros((9, 0)), x), net.risk(x, x[:, :0], x))
    check_risk_arrays(net.to_arrays())
    arrays = net.to_arrays()
    cases = [
        ({k: v for k, v in arrays.items() if k != "std"}, "missing \\['std'\\]"),
        ({**arrays, "w0": arrays["w0"][0]}, "not \\[heads, in, out\\]"),
        ({**arrays, "w0": arrays["w0"][:, :1]}, "layer 0 has shapes"),
        ({**arrays, "b0": np.full_like(arrays["b0"], np.nan)}, "'b0' is not finite floats"),
        ({**arrays, "std": -arrays["std"]}, "std is not positive"),
    ]
    for bad, message in cases:
        with pytest.raises(ValueError, match=message):
            check_risk_arrays(bad)


def test_a_fit_learns_that_one_action_is_unsafe_and_the_other_is_not():
    """A one-step world: from s = 0 the action +1 leads to a violation, -1 to safety, and
    the guide's own next action from the end state is safe (a terminal step)."""
    rng = np.random.default_rng(0)
    n = 512
    action = rng.choice([-1.0, 1.0], n).astype(np.float32)[:, None]
    cost = (action[:, 0] > 0).astype(np.float32)
    data = Transitions(
        obs=np.zeros((n, 1), np.float32),
        goal=np.zeros((n, 0), np.float32),
        action=action,
        next_obs=np.ones((n, 1), np.float32),
        cost=cost,
        terminal=1.0 - cost,
    )
    learner, losses = fit_risk(
        data, StillGuide(), RiskSettings(hidden=(16,), batch_size=64), gradient_steps=1000, seed=0
    )
    risk = learner.net().risk(np.zeros((2, 1)), np.zeros((2, 0)), np.array([[1.0], [-1.0]]))
    assert risk[0] > 0.9 and risk[1] < 0.1, risk
    assert losses[-1] < losses[0]


def test_online_updates_learn_a_new_violation_and_hand_the_estimate_new_weights():
    """Fitted where nothing is unsafe, the critic learns from a round's episodes that an
    action it has not seen fail is unsafe; its state survives a round trip."""
    safe = [episode([False] * 4, terminated=False, episode_id=i) for i in range(8)]
    data = Transitions.of_episodes(safe)
    settings = RiskSettings(hidden=(16,), batch_size=32, gamma=0.5)
    learner, _ = fit_risk(data, StillGuide(), settings, gradient_steps=50, seed=0)
    estimate = RiskEstimate(learner.net(), StillGuide(), eps=0.5)
    estimate.online = OnlineRisk(estimate, data, settings, 300, 1000, seed=0)
    before = estimate.net
    # In this round every step from state 2 on is unsafe.
    round_ = [
        episode([False, True, True, True], terminated=False, episode_id=100 + i) for i in range(8)
    ]
    row = estimate.update_online(round_, env_steps=32)
    assert estimate.net is not before and row["risk_buffer_costs"] == 24
    assert {"risk_loss", "risk_mean", "risk_flagged", "risk_seconds"} <= set(row)
    s1 = np.array([[1.0]])
    assert estimate.risk_after(s1, np.zeros((1, 0)), np.zeros((1, 1)))[0] > 0.5
    state = estimate.online_state()
    other = RiskEstimate(before, StillGuide(), eps=0.5)
    other.online = OnlineRisk(other, data, settings, 300, 1000, seed=0)
    other.load_online_state(state)
    np.testing.assert_array_equal(other.net.weights[0], estimate.net.weights[0])
    assert other.online.buffer.costs == 24


def test_the_buffer_keeps_the_newest_transitions():
    buffer = RiskBuffer(5, 1, 0, 1)
    buffer.add(Transitions.of_episodes([episode([False] * 3, False)]))
    buffer.add(Transitions.of_episodes([episode([True] * 4, False)]))
    assert buffer.size == 5 and buffer.costs == 4
    again = RiskBuffer(5, 1, 0, 1)
    again.load_state_dict(buffer.state_dict())
    assert again.costs == 4 and again.position == buffer.position


def test_risk_settings_are_validated_and_judge_actions_by_default():
    cfg = TrainConfig.build(
        {"task": "FetchPush-v4", "supervisor": {"enabled": True, "estimator": "risk"}}
    )
    assert cfg.supervisor.judges_action
    with pytest.raises(ConfigError, match="risk_gamma"):
        cfg.with_overrides({"supervisor.risk_gamma": 1.0})
    with pytest.raises(ConfigError, match="risk_hidden"):
        cfg.with_overrides({"supervisor.risk_hidden": [16, 0]})
    with pytest.raises(ConfigError, match="risk_recall"):
        cfg.with_overrides({"supervisor.risk_recall": 0.0})
    with pytest.raises(ValueError, match="eps 1.0 is not in"):
        RiskEstimate(hand_built_net(), StillGuide(), 1.0)
