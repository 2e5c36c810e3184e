"""Replay buffer of whole episodes with Hindsight Experience Replay ("future", k).

HER is a buffer concern: the buffer stores episodes as they happened, and sampling
relabels goals. Transitions sit in flat preallocated arrays; each knows where its
episode ends, so relabelling a whole batch is a handful of vectorised numpy ops
rather than a Python loop per sample.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from agent.episode import Episode
from controllers.protocols import RewardFn


@dataclass(frozen=True)
class Batch:
    """Transitions with their (possibly relabelled) goals; leading dims ``[..., B]``."""

    obs: np.ndarray
    goal: np.ndarray
    action: np.ndarray
    reward: np.ndarray
    next_obs: np.ndarray
    terminated: np.ndarray
    """1.0 where the transition reached a true terminal state, else 0.0."""


class HerReplayBuffer:
    """A ring of transitions, written an episode at a time.

    An episode is always stored contiguously: one that does not fit before the end of
    the ring starts again at index 0. Older episodes that a write cuts into are
    invalidated whole, because their remaining transitions would sample future goals
    from the new episode.
    """

    def __init__(
        self,
        capacity: int,
        obs_dim: int,
        goal_dim: int,
        act_dim: int,
        reward_fn: RewardFn | None,
        her_k: int = 4,
    ) -> None:
        if goal_dim > 0 and her_k > 0 and reward_fn is None:
            raise ValueError("HER relabelling needs the task's reward function")
        self.capacity = capacity
        self.reward_fn = reward_fn
        # "future" with ratio k: k relabelled goals per original one.
        self.her_ratio = her_k / (her_k + 1) if goal_dim > 0 else 0.0
        self.obs = np.zeros((capacity, obs_dim), np.float32)
        self.next_obs = np.zeros((capacity, obs_dim), np.float32)
        self.goal = np.zeros((capacity, goal_dim), np.float32)
        self.next_achieved = np.zeros((capacity, goal_dim), np.float32)
        self.action = np.zeros((capacity, act_dim), np.float32)
        self.reward = np.zeros(capacity, np.float32)
        self.terminated = np.zeros(capacity, np.float32)
        self.episode_end = np.zeros(capacity, np.int64)
        """Index one past the last transition of the transition's episode."""
        self.valid = np.zeros(capacity, bool)
        self.position = 0
        self.high_water = 0
        """One past the highest index ever written: what a checkpoint must keep."""
        self.episodes_added = 0
        self._valid_index: np.ndarray | None = None

    @property
    def size(self) -> int:
        return int(self.valid.sum())

    def add(self, episode: Episode) -> None:
        steps = len(episode)
        if steps > self.capacity:
            raise ValueError(f"episode of {steps} steps exceeds the buffer's {self.capacity}")
        start = self.position if self.position + steps <= self.capacity else 0
        end = start + steps
        if self.valid[end - 1]:
            # The old episode that this write cuts into loses its remaining steps.
            old_end = int(self.episode_end[end - 1])
            self.valid[end:old_end] = False
        window = slice(start, end)
        self.obs[window] = episode.obs[:-1]
        self.next_obs[window] = episode.obs[1:]
        self.goal[window] = episode.desired_goal
        self.next_achieved[window] = episode.achieved_goal[1:]
        self.action[window] = episode.actions
        self.reward[window] = episode.rewards
        self.terminated[window] = 0.0
        self.terminated[end - 1] = float(episode.terminated)
        self.episode_end[window] = end
        self.valid[window] = True
        self.position = end
        self.high_water = max(self.high_water, end)
        self.episodes_added += 1
        self._valid_index = None

    def sample(self, batch_size: int, rng: np.random.Generator, n_batches: int = 1) -> Batch:
        """Sample ``n_batches`` minibatches at once: arrays shaped ``[n_batches, batch_size, ...]``.

        Within a training round the buffer does not change, so drawing all of a round's
        minibatches in one call is the same distribution as drawing them one by one.
        """
        if self._valid_index is None:
            self._valid_index = np.flatnonzero(self.valid)
        index = self._valid_index
        if len(index) == 0:
            raise RuntimeError("cannot sample from an empty replay buffer: collect episodes first")
        total = batch_size * n_batches
        i = index[rng.integers(0, len(index), total)]
        goal = self.goal[i]
        if self.her_ratio > 0.0:
            relabel = rng.random(total) < self.her_ratio
            # A future step of the same episode, the current one included, as in
            # baselines' her_sampler (future_t in [t+1, T] over achieved goals ag[0..T]).
            end = self.episode_end[i]
            future = i + (rng.random(total) * (end - i)).astype(np.int64)
            goal[relabel] = self.next_achieved[future[relabel]]
        if self.reward_fn is not None and self.her_ratio > 0.0:
            # The reward of a relabelled transition is the task's reward for the achieved
            # goal it reached (the next achieved goal) under the new goal; recomputing it
            # for the untouched ones too reproduces the stored reward exactly.
            reward = np.asarray(self.reward_fn(self.next_achieved[i], goal), np.float32)
        else:
            reward = self.reward[i]
        shape = (n_batches, batch_size)
        return Batch(
            obs=self.obs[i].reshape(*shape, -1),
            goal=goal.reshape(*shape, -1),
            action=self.action[i].reshape(*shape, -1),
            reward=reward.reshape(shape),
            next_obs=self.next_obs[i].reshape(*shape, -1),
            terminated=self.terminated[i].reshape(shape),
        )

    _ARRAYS = (
        "obs",
        "next_obs",
        "goal",
        "next_achieved",
        "action",
        "reward",
        "terminated",
        "episode_end",
        "valid",
    )

    def state_dict(self) -> dict[str, np.ndarray]:
        """The written part of the ring (not its empty tail) and the write counters."""
        state = {name: getattr(self, name)[: self.high_water] for name in self._ARRAYS}
        state["counters"] = np.array([self.position, self.high_water, self.episodes_added])
        return state

    def load_state_dict(self, state: dict[str, np.ndarray]) -> None:
        position, high_water, episodes_added = (int(v) for v in state["counters"])
        if high_water > self.capacity:
            raise ValueError(f"replay holds {high_water} transitions, capacity is {self.capacity}")
        for name in self._ARRAYS:
            target = getattr(self, name)
            if state[name].shape[1:] != target.shape[1:] or len(state[name]) != high_water:
                raise ValueError(
                    f"replay {name} has shape {state[name].shape}, "
                    f"expected ({high_water}, *{target.shape[1:]})"
                )
            target[:high_water] = state[name]
            target[high_water:] = 0
        self.position, self.high_water, self.episodes_added = position, high_water, episodes_added
        self._valid_index = None
