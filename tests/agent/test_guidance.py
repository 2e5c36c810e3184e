"""The BC term and its filters on hand-built numbers."""

import numpy as np
import pytest
import torch

from agent.guidance import linear_bc_weight, method_of
from agent.learner import Learner
from agent.networks import Actor, TwinCritic
from agent.td3 import BCInputs, actor_loss, bc_indicator, bc_loss, bc_term
from controllers.guides import resolve_guide
from controllers.tasks import GymTask
from tests.agent.test_replay import make_episode
from tests.conftest import tiny_config

NAIVE = method_of("naive")


def test_indicator_is_strict_so_ties_do_not_imitate():
    q_guide = torch.tensor([1.0, 2.0, 3.0, -1.0])
    q_actor = torch.tensor([0.5, 2.0, 4.0, -1.5])
    # The references as the registered filters give them: Q^G's values for qfilter,
    # none (imitate everywhere) for linear; naive's is the learner's Q1, as q_guide here.
    inputs = BCInputs(TwinCritic(3, (4,)), torch.zeros(4, 1), torch.zeros(4, 2), q_guide)
    qfilter = method_of("qfilter").reference(inputs)
    always = method_of("linear").reference(inputs)
    assert bc_indicator(q_guide, q_actor).tolist() == [1.0, 0.0, 0.0, 1.0]
    assert bc_indicator(qfilter, q_actor).tolist() == [1.0, 0.0, 0.0, 1.0]
    assert bc_indicator(always, q_actor).tolist() == [1.0, 1.0, 1.0, 1.0]


def test_qfilter_min_imitates_only_where_both_critics_prefer_the_guide():
    # A one-layer critic with Q1(s, a) = a: the learner's Q1(s, a_G) is the guide's action.
    critic = TwinCritic(2, ())
    with torch.no_grad():
        critic.weights[0].copy_(torch.tensor([[[0.0], [1.0]], [[0.0], [1.0]]]))
        critic.biases[0].zero_()
    q1_guide = torch.tensor([[1.0], [-1.0], [1.0], [0.5], [2.0]])  # Q1(s, a_G)
    q_guide = torch.tensor([1.0, 1.0, -1.0, 0.5, 0.5])  # Q^G(s, a_G)
    q_actor = torch.tensor([0.0, 0.0, 0.0, 0.5, 0.0])  # Q1(s, pi(s))
    inputs = BCInputs(critic, torch.zeros(5, 1), q1_guide, q_guide)
    reference = method_of("qfilter-min").reference(inputs)
    assert reference is not None
    assert reference.tolist() == [1.0, -1.0, -1.0, 0.5, 0.5]
    # both prefer the guide; only Q^G does; only Q1 does; a tie; both, Q^G the smaller
    assert bc_indicator(reference, q_actor).tolist() == [1.0, 0.0, 0.0, 0.0, 1.0]
    # the paper's qfilter imitates in the second case too, naive in the third
    assert bc_indicator(method_of("qfilter").reference(inputs), q_actor)[1] == 1.0
    assert bc_indicator(NAIVE.reference(inputs), q_actor)[2] == 1.0
    assert method_of("qfilter-min").needs_guide_q and method_of("qfilter-min").init_critic_from_qg


def test_bc_loss_is_the_l2_norm_not_its_square_summed_over_the_batch():
    pi = torch.tensor([[0.0, 0.0], [1.0, 1.0], [0.0, 0.0]])
    guide = torch.tensor([[3.0, 4.0], [1.0, 1.0], [0.0, 1.0]])
    assert bc_loss(pi, guide, torch.ones(3)).item() == pytest.approx(5.0 + 0.0 + 1.0)
    assert bc_loss(pi, guide, torch.tensor([0.0, 1.0, 1.0])).item() == pytest.approx(1.0)


def test_linear_schedule_end_points():
    assert linear_bc_weight(2.0, 0, 500_000) == 2.0
    assert linear_bc_weight(2.0, 250_000, 500_000) == pytest.approx(1.0)
    assert linear_bc_weight(2.0, 500_000, 500_000) == 0.0
    assert linear_bc_weight(2.0, 900_000, 500_000) == 0.0


def nets():
    torch.manual_seed(0)
    return Actor(3, 2, (8,)), TwinCritic(5, (8,)), torch.randn(6, 3), torch.rand(6, 2) * 2 - 1


def test_bc_weight_zero_is_exactly_the_td3_actor_loss():
    actor, critic, x, guide_action = nets()
    plain, plain_metrics = actor_loss(actor, critic, x, 0.01)
    # A zero weight, or no actor step in the unit, leaves the term out altogether.
    assert bc_term((True,), guide_action, 0.0, NAIVE) is None
    assert bc_term((False, False), guide_action, 2.0, NAIVE) is None
    assert bc_term((False, True), None, 2.0, NAIVE) is None
    assert bc_term((False, True), guide_action, 2.0, NAIVE) is NAIVE
    with pytest.raises(ValueError, match="a BC weight needs a guidance method"):
        bc_term((True,), guide_action, 2.0, None)
    term = bc_term((True,), guide_action, 0.0, NAIVE)
    zero, metrics = actor_loss(
        actor, critic, x, 0.01, guide_action=guide_action, bc_weight=0.0, guidance_method=term
    )
    assert torch.equal(plain, zero)
    assert "bc_loss" not in metrics and metrics.keys() == plain_metrics.keys()


def test_actor_loss_adds_weighted_bc_where_the_filter_holds():
    actor, critic, x, guide_action = nets()
    plain, _ = actor_loss(actor, critic, x, 0.01)
    loss, metrics = actor_loss(
        actor, critic, x, 0.01, guide_action=guide_action, bc_weight=2.0, guidance_method=NAIVE
    )
    with torch.no_grad():
        pi = actor(x)
        q_pi = critic(torch.cat([x, pi], -1))[0]
        q_g = critic(torch.cat([x, guide_action], -1))[0]
        mask = (q_g > q_pi).float()
        expected_bc = (torch.linalg.vector_norm(guide_action - pi, dim=-1) * mask).sum()
    torch.testing.assert_close(loss, plain + 2.0 * expected_bc)
    torch.testing.assert_close(metrics["bc_loss"], expected_bc)
    assert metrics["qfilter_fraction"].item() == pytest.approx(mask.mean().item())
    assert 0.0 < mask.mean().item() < 1.0  # the hand-built case exercises both branches


def test_qfilter_compares_against_the_given_guide_q_values():
    actor, critic, x, guide_action = nets()
    high = torch.full((6,), 100.0)
    qfilter = method_of("qfilter")
    _, metrics = actor_loss(
        actor,
        critic,
        x,
        0.0,
        guide_action=guide_action,
        bc_weight=2.0,
        guidance_method=qfilter,
        q_guide=high,
    )
    assert metrics["qfilter_fraction"].item() == 1.0
    with pytest.raises(ValueError, match="needs the guide's Q-values"):
        actor_loss(
            actor, critic, x, 0.0, guide_action=guide_action, bc_weight=2.0, guidance_method=qfilter
        )


def test_guide_action_is_recomputed_under_the_relabelled_goal():
    cfg = tiny_config(method="naive")
    task = GymTask("FetchReach-v4")
    guide = resolve_guide("FetchReach-v4")
    learner = Learner(cfg, task.info().shape, guide)
    # Episodes in FetchReach's shapes: obs 10 wide, goals 3, actions 4.
    for i in range(3):
        e = make_episode(i, steps=10, goal_dim=2)
        obs = np.concatenate([np.pad(e.achieved_goal, ((0, 0), (0, 1))), np.zeros((11, 7))], 1)
        learner.add_episodes(
            [
                type(e)(
                    episode_id=i,
                    policy_version=0,
                    obs=obs.astype(np.float32),
                    achieved_goal=np.pad(e.achieved_goal, ((0, 0), (0, 1))).astype(np.float32),
                    desired_goal=np.pad(e.desired_goal, ((0, 0), (0, 1))).astype(np.float32),
                    actions=np.zeros((10, 4), np.float32),
                    rewards=e.rewards,
                    terminated=False,
                    success=0.0,
                )
            ]
        )
    batch = learner.buffer.sample(64, np.random.default_rng(0))
    tensors = learner.to_tensors(batch)
    assert tensors.guide_action is not None
    np.testing.assert_array_equal(
        tensors.guide_action.numpy()[0], guide.act(batch.obs[0], batch.goal[0])
    )
    relabelled = batch.goal[0, :, 0] < 100
    original_goal = np.full_like(batch.goal[0], 100.0)
    original_goal[:, 2] = 0.0
    stale = guide.act(batch.obs[0], original_goal)
    assert not np.allclose(tensors.guide_action.numpy()[0][relabelled], stale[relabelled])


def reach_learner(method: str) -> Learner:
    """A learner on FetchReach's shapes with 30 steps of hand-built episodes in its buffer."""
    learner = Learner(
        tiny_config(method=method),
        GymTask("FetchReach-v4").info().shape,
        resolve_guide("FetchReach-v4"),
    )
    rng = np.random.default_rng(1)
    for i in range(3):
        e = make_episode(i, steps=10, goal_dim=2)
        learner.add_episodes(
            [
                type(e)(
                    episode_id=i,
                    policy_version=0,
                    obs=rng.normal(size=(11, 10)).astype(np.float32),
                    achieved_goal=np.pad(e.achieved_goal, ((0, 0), (0, 1))).astype(np.float32),
                    desired_goal=np.pad(e.desired_goal, ((0, 0), (0, 1))).astype(np.float32),
                    actions=rng.uniform(-1, 1, (10, 4)).astype(np.float32),
                    rewards=e.rewards,
                    terminated=False,
                    success=0.0,
                )
            ]
        )
    return learner


def test_guide_actions_are_computed_for_the_actor_steps_minibatches_alone():
    learner = reach_learner("naive")
    batch = learner.buffer.sample(16, np.random.default_rng(0), n_batches=4)
    actor_steps = np.array([False, True, False, True])
    every = learner.to_tensors(batch).guide_action
    chosen = learner.to_tensors(batch, actor_steps).guide_action
    assert every is not None and chosen is not None
    torch.testing.assert_close(chosen[actor_steps], every[actor_steps], rtol=0, atol=0)
    assert torch.count_nonzero(chosen[~actor_steps]) == 0
    assert torch.count_nonzero(every[~actor_steps]) > 0


def test_a_round_trains_the_same_whether_or_not_critic_only_steps_get_guide_actions():
    """The BC term is the actor's: guide actions on the critic-only steps are never read."""
    trained = []
    for skip in (True, False):
        learner = reach_learner("naive")
        if not skip:
            full = learner.to_tensors
            learner.to_tensors = lambda batch, _actor_steps=None, full=full: full(batch)
        metrics = learner.train(7)  # odd, so the next round starts on the other parity
        metrics2 = learner.train(6)
        trained.append((metrics, metrics2, learner.td3.actor.state_dict()))
    (m_a, m2_a, actor_a), (m_b, m2_b, actor_b) = trained
    assert m_a == m_b and m2_a == m2_b
    assert "qfilter_fraction" in m_a
    for name, value in actor_a.items():
        torch.testing.assert_close(value, actor_b[name], rtol=0, atol=0)


def test_method_none_ignores_a_guide_and_guided_methods_need_one():
    shape = GymTask("FetchReach-v4").info().shape
    assert Learner(tiny_config(), shape, resolve_guide("FetchReach-v4")).guide is None
    with pytest.raises(ValueError, match="needs a guide"):
        Learner(tiny_config(method="linear"), shape)
