import numpy as np
import pytest

from agent.episode import Episode
from agent.replay import HerReplayBuffer


def sparse_reward(achieved, goal):
    """The Fetch reward: -1 unless within 0.05 of the goal."""
    return -(np.linalg.norm(achieved - goal, axis=-1) > 0.05).astype(np.float32)


def make_episode(episode_id, steps=5, goal_dim=2, offset=0.0):
    """Achieved goal at step t is (t + offset, 0): every step's goal is distinct."""
    ag = np.stack([np.arange(steps + 1) + offset, np.zeros(steps + 1)], axis=1)
    obs = np.concatenate([ag, np.full((steps + 1, 1), episode_id)], axis=1)
    dg = np.tile([100.0, 100.0], (steps, 1))
    return Episode(
        episode_id=episode_id,
        policy_version=0,
        obs=obs.astype(np.float32),
        achieved_goal=ag.astype(np.float32),
        desired_goal=dg.astype(np.float32),
        actions=np.zeros((steps, 1), np.float32),
        rewards=sparse_reward(ag[1:], dg),
        terminated=False,
        success=0.0,
    )


def test_her_future_goals_come_from_the_same_episode_and_not_the_past():
    buf = HerReplayBuffer(100, 3, 2, 1, sparse_reward, her_k=4)
    for i in range(3):
        buf.add(make_episode(i, offset=10.0 * i))
    batch = buf.sample(2000, np.random.default_rng(0))
    obs, goal = batch.obs[0], batch.goal[0]
    relabelled = goal[:, 0] < 100
    # k = 4: about 80% relabelled.
    assert 0.75 < relabelled.mean() < 0.85
    t = obs[relabelled, 0] - 10.0 * obs[relabelled, 2]  # the step the transition left
    future_t = goal[relabelled, 0] - 10.0 * obs[relabelled, 2]
    # The goal is the achieved goal of a future step of the same episode: ag[t+1..T].
    assert np.all(future_t >= t + 1)
    assert np.all(future_t <= 5)
    # Every future offset is used, including the very next step.
    assert set(np.unique(future_t - t)) == {1, 2, 3, 4, 5}


def test_relabelled_rewards_equal_compute_reward_on_next_achieved_goal():
    buf = HerReplayBuffer(100, 3, 2, 1, sparse_reward, her_k=4)
    buf.add(make_episode(0))
    batch = buf.sample(500, np.random.default_rng(1))
    next_achieved = batch.next_obs[0, :, :2]
    np.testing.assert_array_equal(batch.reward[0], sparse_reward(next_achieved, batch.goal[0]))
    # Relabelling with the very next step's goal is a success: reward 0 appears.
    assert (batch.reward[0] == 0).any() and (batch.reward[0] == -1).any()


def test_k_zero_keeps_the_original_goals():
    buf = HerReplayBuffer(100, 3, 2, 1, sparse_reward, her_k=0)
    buf.add(make_episode(0))
    batch = buf.sample(200, np.random.default_rng(2))
    assert np.all(batch.goal == 100.0)
    assert np.all(batch.reward == -1.0)


def test_stacked_sampling_shapes():
    buf = HerReplayBuffer(100, 3, 2, 1, sparse_reward)
    buf.add(make_episode(0))
    batch = buf.sample(8, np.random.default_rng(0), n_batches=4)
    assert batch.obs.shape == (4, 8, 3)
    assert batch.goal.shape == (4, 8, 2)
    assert batch.reward.shape == (4, 8)


def test_ring_wraps_and_invalidates_the_episode_it_cuts_into():
    buf = HerReplayBuffer(12, 3, 2, 1, sparse_reward)
    buf.add(make_episode(0))  # [0, 5)
    buf.add(make_episode(1))  # [5, 10)
    buf.add(make_episode(2))  # does not fit at 10: wraps to [0, 5)
    assert buf.position == 5
    assert buf.size == 10
    buf.add(make_episode(3, steps=3))  # [5, 8) cuts into episode 1: [8, 10) invalid
    assert buf.size == 8
    batch = buf.sample(1000, np.random.default_rng(0))
    assert set(np.unique(batch.obs[0, :, 2])) == {2.0, 3.0}


def test_sampling_an_empty_buffer_says_so():
    buf = HerReplayBuffer(100, 3, 2, 1, sparse_reward)
    with pytest.raises(RuntimeError, match="empty replay buffer"):
        buf.sample(4, np.random.default_rng(0))


def test_state_round_trip():
    buf = HerReplayBuffer(100, 3, 2, 1, sparse_reward)
    buf.add(make_episode(0))
    buf.add(make_episode(1))
    other = HerReplayBuffer(100, 3, 2, 1, sparse_reward)
    other.load_state_dict(buf.state_dict())
    a = buf.sample(50, np.random.default_rng(5))
    b = other.sample(50, np.random.default_rng(5))
    np.testing.assert_array_equal(a.goal, b.goal)
    np.testing.assert_array_equal(a.obs, b.obs)
    assert len(buf.state_dict()["obs"]) == 10  # only the written part is kept
