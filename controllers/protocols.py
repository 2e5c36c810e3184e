"""The small protocols that tasks, guides and the learned policy share.

Nothing here imports gymnasium: ``agent/`` builds on these without pulling in a
simulator, and a guide written against them runs anywhere the episode loop runs.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from typing import NamedTuple, Protocol

import numpy as np

RewardFn = Callable[[np.ndarray, np.ndarray], np.ndarray]
"""Vectorised reward of reaching ``achieved_goal [N, g]`` when the goal is ``goal [N, g]``."""

GuideFn = Callable[[np.ndarray, np.ndarray], np.ndarray]
"""A guide: a pure, batched ``(obs [B, o], goal [B, g]) -> actions [B, a]`` in ``[-1, 1]``."""


class Actor(Protocol):
    """Anything that acts: the learned policy or a guide, so that control can pass
    between them without either knowing which is which."""

    def act(self, obs: np.ndarray, goal: np.ndarray) -> np.ndarray:
        """Batched: ``obs [B, obs_dim]``, ``goal [B, goal_dim]`` to actions ``[B, act_dim]``
        in ``[-1, 1]``."""
        ...


class StepResult(NamedTuple):
    obs: np.ndarray
    achieved_goal: np.ndarray
    desired_goal: np.ndarray
    reward: float
    terminated: bool
    truncated: bool
    success: float
    unsafe: bool = False
    """The task's own unsafe predicate after the step; False for tasks that define none."""
    unsafe_by: tuple[tuple[str, bool], ...] = ()
    """Each registered predicate by name, whether it fired after the step (``unsafe`` is
    also True where the environment reported it itself)."""


class Decision(NamedTuple):
    """What a supervisor made of one proposed action."""

    action: np.ndarray
    """The action to apply: the proposed one, or the guide's."""
    guide_acted: bool
    """True when the supervisor gave this step to the guide."""
    takeover: bool
    """True on the step where control passed from the learner to the guide."""
    margin: float
    """The margin decided on: 1 deep inside the estimated region of attraction, 0 on its
    boundary, negative outside; of the state, or, for a rule that judges actions, of the
    state the proposed action leads to (unless the guide held control)."""


class Supervisor(Protocol):
    """Watches every step and hands control to the guide when the state needs it."""

    def reset(self) -> None:
        """Forget the last episode: the learner has control at the start of each."""
        ...

    def decide(self, obs: np.ndarray, goal: np.ndarray, proposed: np.ndarray) -> Decision:
        """One step, unbatched: let ``proposed`` through or replace it with the guide's."""
        ...


class ArrayEnv(Protocol):
    """An environment seen as arrays; actions in ``[-1, 1]``."""

    def reset(self, seed: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Start an episode from the initial state and goal that ``seed`` determines;
        return ``(obs, achieved_goal, desired_goal)``."""
        ...

    def step(self, action: np.ndarray) -> StepResult: ...


@dataclass(frozen=True)
class TaskShape:
    """What the learner must know of a task: sizes, reward function and reward range."""

    obs_dim: int
    goal_dim: int
    act_dim: int
    reward_fn: RewardFn | None
    """Vectorised ``compute_reward(achieved_goal, goal)``; needed for HER."""
    reward_range: tuple[float, float] | None
    """Per-step reward bounds, for clipping critic targets; None when unknown."""
