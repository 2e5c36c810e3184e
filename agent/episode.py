"""Whole episodes as arrays: what the episode loop produces and the learner consumes."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class Episode:
    """One episode, ``T`` steps long.

    Goal arrays have width 0 for tasks without goals. Actions are in the policy's
    units, ``[-1, 1]`` per dimension; the task adapter scales them to the plant.
    """

    episode_id: int
    policy_version: int
    obs: np.ndarray
    """``[T+1, obs_dim]``: every observation, the final one included."""
    achieved_goal: np.ndarray
    """``[T+1, goal_dim]``: the achieved goal beside each observation."""
    desired_goal: np.ndarray
    """``[T, goal_dim]``: the goal in force at each step."""
    actions: np.ndarray
    """``[T, act_dim]``: the actions applied."""
    rewards: np.ndarray
    """``[T]``: the rewards received."""
    terminated: bool
    """True when the last step reached a true terminal state (no bootstrapping from it);
    False when the episode ended on its time limit (bootstrapping goes on, as in the paper)."""
    success: float
    """The task's ``is_success`` after the last step; NaN for tasks that define none."""

    def __len__(self) -> int:
        return len(self.actions)

    @property
    def total_reward(self) -> float:
        return float(self.rewards.sum())
