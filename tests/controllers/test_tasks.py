import numpy as np
import pytest

from agent.rollout import run_episode
from controllers.tasks import GymTask, UnknownTaskError, fixed_test_seeds


class ZeroActor:
    def __init__(self, act_dim):
        self.act_dim = act_dim

    def act(self, obs, goal):
        return np.zeros((len(obs), self.act_dim), np.float32)


def test_fetch_task_shape_reward_and_test_set():
    task = GymTask("FetchReach-v4")
    info = task.info()
    assert info.goal_conditioned
    assert (info.shape.obs_dim, info.shape.goal_dim, info.shape.act_dim) == (10, 3, 4)
    assert info.shape.reward_range == (-1.0, 0.0)
    assert info.max_episode_steps == 50
    # The test set is the same pairs on every call and in every process.
    first = [task.reset(seed)[2] for seed in fixed_test_seeds(3)]
    again = [GymTask("FetchReach-v4").reset(seed)[2] for seed in fixed_test_seeds(3)]
    np.testing.assert_array_equal(np.stack(first), np.stack(again))
    assert not np.allclose(first[0], first[1])


def test_vectorised_reward_matches_the_environments_own_reward():
    task = GymTask("FetchReach-v4")
    episode = run_episode(task, ZeroActor(4), episode_id=0, reset_seed=5)
    assert len(episode) == 50
    recomputed = task.compute_reward(episode.achieved_goal[1:], episode.desired_goal)
    np.testing.assert_array_equal(recomputed, episode.rewards)
    # A goal placed on the achieved goal pays 0.
    assert task.compute_reward(episode.achieved_goal[:1], episode.achieved_goal[:1])[0] == 0.0


def test_box_observation_task_has_no_goals():
    task = GymTask("Pendulum-v1")
    info = task.info()
    assert not info.goal_conditioned
    assert info.shape.goal_dim == 0 and info.shape.reward_fn is None
    assert info.shape.reward_range is None
    episode = run_episode(task, ZeroActor(1), episode_id=0, reset_seed=1)
    assert episode.desired_goal.shape == (200, 0)
    assert np.isnan(episode.success)


def test_actions_are_scaled_to_the_action_box():
    task = GymTask("Pendulum-v1")  # torque in [-2, 2]
    task.reset(0)
    task.step(np.array([1.0], np.float32))
    assert task.env.unwrapped.last_u == pytest.approx(2.0)


def test_unknown_task_suggests_close_ids():
    with pytest.raises(UnknownTaskError, match="did you mean FetchPush-v4"):
        GymTask("FetchPsh-v4")


def test_discrete_action_task_is_refused():
    with pytest.raises(UnknownTaskError, match="Discrete action space"):
        GymTask("CartPole-v1")


def test_fetch_object_off_the_table_is_unsafe():
    task = GymTask("FetchPush-v4")
    task.reset(fixed_test_seeds(1)[0])
    assert not task.step(np.zeros(4, np.float32)).unsafe  # resting on the table
    # Put the object beyond the table's edge: it falls to the floor.
    env = task.env.unwrapped
    qpos = env._utils.get_joint_qpos(env.model, env.data, "object0:joint").copy()
    qpos[0] += 1.0
    env._utils.set_joint_qpos(env.model, env.data, "object0:joint", qpos)
    unsafe = [task.step(np.zeros(4, np.float32)).unsafe for _ in range(20)]
    assert not unsafe[0] and unsafe[-1]
    reach = GymTask("FetchReach-v4")
    reach.reset(fixed_test_seeds(1)[0])
    assert reach.step(np.zeros(4, np.float32)).unsafe is False  # moves no object
