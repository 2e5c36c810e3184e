"""Unsafe predicates for tasks whose environments report none (the Fetch tasks).

A task's registry entry (``controllers.registry``) names its predicates; a task that
reports its own (``info["unsafe"]``, as CartPoleGoal does) needs none. These count
safety violations only; the supervisor never reads them.
"""

from __future__ import annotations

from collections.abc import Callable

import numpy as np

OBJECT_Z = slice(5, 6)
"""The object's height in a Fetch observation (object position is 3:6)."""
OFF_TABLE_DROP = 0.1
"""The object is off the table once it is this far (m) below where it started: the
table top is flat, so an object on it never sinks; a pushed or slid block that goes over
an edge falls to the floor, 0.4 m down."""

UnsafeFn = Callable[[np.ndarray, np.ndarray], bool]
"""``(obs, first_obs_of_the_episode) -> unsafe``."""


def object_off_table(obs: np.ndarray, first_obs: np.ndarray) -> bool:
    return bool(obs[OBJECT_Z][0] < first_obs[OBJECT_Z][0] - OFF_TABLE_DROP)
