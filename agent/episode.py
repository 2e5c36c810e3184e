"""Whole episodes as arrays: what the episode loop produces and the learner consumes."""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

NAME_SEP = ";"
"""Joins the predicate names of ``Episode.unsafe_names`` (a plain string on the wire)."""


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
    guide_acted: np.ndarray = field(default_factory=lambda: np.zeros(0, bool))
    """``[T]``: True where the supervisor gave the step to the guide (``actions`` then holds
    the guide's action, the one applied). All False without a supervisor."""
    takeover: np.ndarray = field(default_factory=lambda: np.zeros(0, bool))
    """``[T]``: True on the steps where control passed from the learner to the guide."""
    margin: np.ndarray = field(default_factory=lambda: np.zeros(0, np.float32))
    """``[T]``: the margin the supervisor decided on: of the state each action was taken
    in, or, where its rule judges actions, of where the learner's proposed action leads
    (on the steps the guide held control, the state's); NaN without a supervisor."""
    unsafe: np.ndarray = field(default_factory=lambda: np.zeros(0, bool))
    """``[T]``: the task's own unsafe predicate after each step (never the estimate's)."""
    unsafe_by: np.ndarray = field(default_factory=lambda: np.zeros((0, 0), bool))
    """``[T, P]``: each of the task's named predicates after each step, in the order of
    ``unsafe_names``; width 0 for a task with none (``unsafe`` is their any, or the
    environment's own report)."""
    unsafe_names: str = ""
    """The predicates' names, one per column of ``unsafe_by``, joined by ``NAME_SEP``."""

    def __post_init__(self) -> None:
        # Episodes built without the supervisor's records get the "no supervisor" ones.
        steps = len(self.actions)
        for name, fill in (("guide_acted", False), ("takeover", False), ("unsafe", False)):
            if len(getattr(self, name)) != steps:
                object.__setattr__(self, name, np.full(steps, fill, bool))
        if len(self.unsafe_by) != steps:
            object.__setattr__(self, "unsafe_by", np.zeros((steps, 0), bool))
        if len(self.margin) != steps:
            object.__setattr__(self, "margin", np.full(steps, np.nan, np.float32))

    def __len__(self) -> int:
        return len(self.actions)

    @property
    def total_reward(self) -> float:
        return float(self.rewards.sum())

    @property
    def violated(self) -> bool:
        """Whether the episode entered the task's unsafe set at any step."""
        return bool(self.unsafe.any())

    def violated_by(self) -> dict[str, bool]:
        """Per named predicate, whether it fired at any step of the episode."""
        names = self.unsafe_names.split(NAME_SEP) if self.unsafe_names else []
        return {n: bool(self.unsafe_by[:, i].any()) for i, n in enumerate(names)}
