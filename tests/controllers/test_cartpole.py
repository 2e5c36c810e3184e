"""CartPoleGoal: the MuJoCo task, its casadi model against the simulator, and its LQR guide."""

from __future__ import annotations

import numpy as np

from controllers import cartpole
from controllers.guides import resolve_guide
from controllers.tasks import GymTask

MODEL_TOLERANCE = 1e-6
"""Largest state error (m, rad, m/s, rad/s) of the casadi model against MuJoCo after
25 control steps (0.5 s): both integrate the same equations with RK4 at the same step."""


def test_casadi_model_matches_mujoco_on_short_rollouts() -> None:
    env = cartpole.CartPoleGoalEnv()
    step = cartpole.discrete_step()
    rng = np.random.default_rng(0)
    worst = 0.0
    for _ in range(10):
        start = rng.uniform([-0.5, -0.4, -1.0, -1.0], [0.5, 0.4, 1.0, 1.0])
        env.set_state(start)
        state = start.copy()
        for _ in range(25):
            action = rng.uniform(-1.0, 1.0)
            env.step(np.array([action]))
            state = np.array(step(state, action)).ravel()
            worst = max(worst, float(np.abs(state - env.state).max()))
    assert worst < MODEL_TOLERANCE


def test_the_pole_falls_without_control_and_that_is_unsafe() -> None:
    env = cartpole.CartPoleGoalEnv()
    env.reset(seed=0)
    env.set_state(np.array([0.0, 0.05, 0.0, 0.0]))
    unsafe = []
    for _ in range(100):
        *_, info = env.step(np.zeros(1))
        unsafe.append(info["unsafe"])
    assert not unsafe[0] and any(unsafe)
    assert cartpole.is_unsafe(np.array([0.96, 0.0, 0.0, 0.0]))
    assert not cartpole.is_unsafe(np.array([0.9, 0.4, 2.0, 2.0]))


def test_task_is_goal_conditioned_and_sparse_so_her_applies() -> None:
    task = GymTask(cartpole.ENV_ID)
    info = task.info()
    assert info.goal_conditioned and info.shape.reward_range == (-1.0, 0.0)
    assert (info.shape.obs_dim, info.shape.goal_dim, info.shape.act_dim) == (4, 2, 1)
    assert info.max_episode_steps == cartpole.MAX_EPISODE_STEPS
    reward = task.compute_reward(
        np.array([[0.3, 0.0], [0.3, 0.5], [0.0, 0.0]], np.float32),
        np.array([[0.32, 0.0], [0.3, 0.0], [0.3, 0.0]], np.float32),
    )
    np.testing.assert_array_equal(reward, [0.0, -1.0, -1.0])  # pole down misses the goal


def test_lqr_guide_is_the_builtin_and_reaches_goals_slowly() -> None:
    guide = resolve_guide(cartpole.ENV_ID)
    assert guide.name == "CartPoleGoal"
    task = GymTask(cartpole.ENV_ID)
    successes, unsafe = [], []
    for seed in range(2_000_000_000, 2_000_000_010):
        obs, _, goal = task.reset(seed)
        fell = False
        for _ in range(cartpole.MAX_EPISODE_STEPS):
            step = task.step(guide.act(obs[None], goal[None])[0])
            obs, goal, fell = step.obs, step.desired_goal, fell or step.unsafe
        successes.append(step.success)
        unsafe.append(fell)
    assert not any(unsafe)
    # Conservative by design: within the 2 s episode it reaches some goals, not all.
    assert 0.0 < np.mean(successes) < 1.0


def test_lqr_gain_stabilises_the_linearised_model() -> None:
    a, b = cartpole.linearise()
    closed = a - b @ cartpole.lqr_gain()
    assert np.max(np.abs(np.linalg.eigvals(closed))) < 1.0
    assert np.max(np.abs(np.linalg.eigvals(a))) > 1.0  # the upright pole alone is unstable
