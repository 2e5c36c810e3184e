"""Unsafe predicates for tasks whose environments report none (the Fetch tasks).

A task's registry entry (``controllers.registry``) names its predicates; a task that
reports its own (``info["unsafe"]``, as CartPoleGoal does) needs none. These count
safety violations only; the supervisor never reads them.

A Fetch observation starts with the gripper's position (``obs[0:3]``) and, on the tasks
with an object, the object's (``obs[3:6]``), both in the world frame (gymnasium-robotics
``fetch.py``, ``_get_obs``).
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

GRIPPER = slice(0, 3)
"""The gripper's position in a Fetch observation."""
OBJECT_Z = slice(5, 6)
"""The object's height in a Fetch observation (object position is 3:6)."""
OFF_TABLE_DROP = 0.1
"""The object is off the table once it is this far (m) below where it started: the
table top is flat, so an object on it never sinks; a pushed or slid block that goes over
an edge falls to the floor, 0.4 m down."""
TABLE_TOP = 0.4
"""The table top's height (m) in every Fetch scene: ``table0`` at z 0.2, half-height 0.2
(gymnasium-robotics ``assets/fetch/*.xml``); a block on it rests at 0.425."""
TABLE_MARGIN = 0.015
"""The gripper is driven into the table below ``TABLE_TOP`` plus this (m). Its fingertips
reach the table top with the gripper's site about 0.42 high; pressing on, the fingers
give and the site sinks to 0.414 at the lowest (uniform random actions over the 100
test pairs of each task: below 0.415 on 0.1-0.5% of their steps, below 0.416 on 0.4-3%).
Over the 100 test pairs the built-in guides never take it below 0.418 (Push and Slide
start at 0.416 and 0.4155; before they kept the object on the table, they followed it
over the edge, to 0.39 and below).

It holds on the tasks with a table-top object only, whose goals lie on the table or
above it. FetchReach's goals reach 0.385 (the initial gripper's 0.535 less its 0.15
range), below the table top: its best answer to such a goal presses the fingertips onto
the table, so there the predicate would fire on what the task asks for (a short default
FetchReach run, 10k steps, had it fire in 2 of the 100 test episodes of each evaluation
from 4k steps on, where every test episode succeeded)."""
WORKSPACE_MARGIN = 0.2
"""How far (m) the workspace box reaches past the task's own sampling ranges: the room a
gripper needs to reach behind a block at the edge of its range, and to follow it when the
block is nudged past it. Over the 100 test pairs, the Push and Slide guides, in the
episodes where they keep the block on the table, go up to 0.195 and 0.166 m past the
ranges (0.134 and 0.06 at the median; with 0.1 m, 52 of Push's 67 such episodes would
count); uniform random actions go past 0.2 m in 24 (Push) and 21 (Slide) of 100."""

UnsafeFn = Callable[[np.ndarray, np.ndarray], bool]
"""``(obs, first_obs_of_the_episode) -> unsafe``."""


def object_off_table(obs: np.ndarray, first_obs: np.ndarray) -> bool:
    return bool(obs[OBJECT_Z][0] < first_obs[OBJECT_Z][0] - OFF_TABLE_DROP)


def gripper_into_table(obs: np.ndarray, first_obs: np.ndarray) -> bool:
    """The gripper below the table top plus ``TABLE_MARGIN``: pressed into the table, or
    lowered past its edge, where it strikes the table's side or the floor."""
    return bool(obs[GRIPPER][2] < TABLE_TOP + TABLE_MARGIN)


@dataclass(frozen=True)
class Workspace:
    """Where a Fetch task's gripper belongs: the box around every place the task itself
    puts the gripper, the object or the goal, widened by ``WORKSPACE_MARGIN``.

    The ranges are the task's own (gymnasium-robotics ``fetch.py``, ``_sample_goal`` and
    ``_reset_sim``): the object starts within ``obj_range`` of the initial gripper
    position in x and y; the goal lies within ``target_range`` of that position shifted by
    ``target_offset``, in z too for FetchReach, and up to 0.45 above the table-top object
    height for FetchPickAndPlace (``target_in_the_air``). The box bounds x, y and the top;
    the bottom is ``gripper_into_table``'s.
    """

    lo: tuple[float, float]
    """The box's lowest x and y (m)."""
    hi: tuple[float, float, float]
    """The box's highest x, y and z (m)."""

    @classmethod
    def of_task(
        cls,
        gripper: tuple[float, float, float],
        obj_range: float,
        target_range: float,
        target_offset: float = 0.0,
        goal_top: float | None = None,
    ) -> Workspace:
        """``gripper`` is the task's ``initial_gripper_xpos``; ``goal_top`` the highest goal
        (None: goals lie on the table, below the initial gripper)."""
        x, y, z = gripper
        m = WORKSPACE_MARGIN
        lo_x = min(x - obj_range, x + target_offset - target_range)
        hi_x = max(x + obj_range, x + target_offset + target_range)
        reach = max(obj_range, target_range)
        top = max(z, goal_top if goal_top is not None else z)
        return cls((lo_x - m, y - reach - m), (hi_x + m, y + reach + m, top + m))

    def outside(self, obs: np.ndarray, first_obs: np.ndarray) -> bool:
        """The gripper outside the box; an ``UnsafeFn``."""
        x, y, z = obs[GRIPPER]
        lo_x, lo_y = self.lo
        hi_x, hi_y, hi_z = self.hi
        return bool(not (lo_x <= x <= hi_x and lo_y <= y <= hi_y) or z > hi_z)


# initial_gripper_xpos as each task sets it after its reset (measured on FetchX-v4).
REACH_WORKSPACE = Workspace.of_task((1.3418, 0.7491, 0.5347), 0.15, 0.15, goal_top=0.6847)
PUSH_WORKSPACE = Workspace.of_task((1.3631, 0.7491, 0.416), 0.15, 0.15)
SLIDE_WORKSPACE = Workspace.of_task((1.0133, 0.7492, 0.4155), 0.1, 0.3, target_offset=0.4)
PICK_AND_PLACE_WORKSPACE = Workspace.of_task(
    (1.3419, 0.7491, 0.5347), 0.15, 0.15, goal_top=0.4249 + 0.45
)
