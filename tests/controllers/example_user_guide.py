"""A user's own guide, loaded by import path in the tests (see controllers/README.md)."""

import numpy as np


def straight_to_goal(obs: np.ndarray, goal: np.ndarray) -> np.ndarray:
    """FetchReach: move the grip towards the goal at half the built-in gain."""
    move = np.clip(5.0 * (goal - obs[:, 0:3]), -1.0, 1.0)
    return np.concatenate([move, np.zeros((len(obs), 1))], axis=1)


class Stateful:
    def act(self, obs, goal):
        return straight_to_goal(obs, goal)


with_act = Stateful()
not_callable = 42
