"""A user's Push guide that is unsafe on its own: it shoves the block towards the robot
(-x) at full speed whatever the goal, over the table's near edge. The tests of the guide
check use it."""

from __future__ import annotations

import numpy as np

from controllers.fetch_guides import PUSH_APPROACH, get_behind

TOWARDS_THE_ROBOT = np.array([-1.0, 0.0, 0.0])


def off_the_edge(obs: np.ndarray, goal: np.ndarray) -> np.ndarray:
    """Behind the block as the built-in guide gets there, then a full-speed shove."""
    grip, block = obs[:, 0:3], obs[:, 3:6]
    direction = np.broadcast_to(TOWARDS_THE_ROBOT, grip.shape)
    pushing, approach = get_behind(grip, block, direction, PUSH_APPROACH)
    shove = block - grip + 0.2 * direction
    shove[:, 2] = block[:, 2] - grip[:, 2]
    move = np.where(pushing[:, None], shove, approach)
    return np.clip(np.concatenate([10.0 * move, -np.ones((len(obs), 1))], axis=1), -1.0, 1.0)
