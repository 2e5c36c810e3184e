"""Task definitions: a gymnasium environment by id, seen as arrays, and its fixed test set.

Any goal-conditioned gymnasium task (a Dict observation with ``observation``,
``achieved_goal`` and ``desired_goal``, and ``compute_reward``) trains with HER; a
plain Box-observation task trains without it (its goal arrays have width 0). What
Shepherd knows of a task beyond its id (its guide, unsafe predicates, model) is in
``controllers.registry``; a task named by import path (``my_tasks:ReachTarget-v0``)
imports its module first.

What Shepherd needs of an environment, each checked when a task is made, with a one-line
``UnknownTaskError`` naming what is missing: a bounded Box action space; a Box
observation, or a Dict one of 1-D Boxes under ``observation``, ``achieved_goal`` and
``desired_goal`` with a ``compute_reward(achieved_goal, desired_goal, info)`` that takes
batches of goals (HER relabels with it) and an ``info["is_success"]`` from ``step`` (the
test success rate); and a ``reset(seed=...)`` that gives the same initial state for the
same seed (the fixed test pairs are seeds).
"""

from __future__ import annotations

import difflib
from dataclasses import dataclass
from typing import Any

import gymnasium as gym
import numpy as np

from controllers.protocols import StepResult, TaskShape
from controllers.registry import (
    TaskModuleError,
    gym_id,
    make_known,
    task_family,
    unsafe_predicates,
)

TEST_SET_SIZE = 100
TEST_SET_BASE_SEED = 2_000_000_000
"""Test pair ``i`` of every task is the initial state and goal of ``reset(seed=BASE + i)``:
the same pairs for every run, seed and method of a task."""

GOAL_KEYS = ("observation", "achieved_goal", "desired_goal")


class UnknownTaskError(ValueError):
    """The task id names no registered gymnasium environment, or one Shepherd cannot train."""


def fixed_test_seeds(size: int = TEST_SET_SIZE) -> list[int]:
    return [TEST_SET_BASE_SEED + i for i in range(size)]


@dataclass(frozen=True)
class TaskInfo:
    env_id: str
    shape: TaskShape
    goal_conditioned: bool
    max_episode_steps: int | None


class GymTask:
    """A gymnasium environment behind the ``ArrayEnv`` protocol of the episode loop.

    Actions arrive in ``[-1, 1]`` and are scaled to the environment's action box.
    """

    def __init__(self, env_id: str, max_episode_steps: int | None = None) -> None:
        self.env_id = env_id
        self.env = make_env(env_id, max_episode_steps)
        space = self.env.observation_space
        self.goal_conditioned = isinstance(space, gym.spaces.Dict)
        action_space = self.env.action_space
        if not isinstance(action_space, gym.spaces.Box):
            raise UnknownTaskError(
                f"task '{env_id}' has a {type(action_space).__name__} "
                "action space; Shepherd trains continuous (Box) actions only"
            )
        self._low = action_space.low.astype(np.float64)
        self._high = action_space.high.astype(np.float64)
        if not (np.all(np.isfinite(self._low)) and np.all(np.isfinite(self._high))):
            raise UnknownTaskError(f"task '{env_id}' has an unbounded action space")
        self.act_dim = int(np.prod(action_space.shape))
        if self.goal_conditioned and not callable(
            getattr(self.env.unwrapped, "compute_reward", None)
        ):
            raise UnknownTaskError(
                f"task '{env_id}' has goal-conditioned observations but its environment has no "
                "compute_reward(achieved_goal, desired_goal, info), which HER relabels with"
            )
        self._unsafe = tuple(unsafe_predicates(env_id).items())
        self._first_obs = np.zeros(0, np.float32)

    def _split(self, obs: Any) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        if self.goal_conditioned:
            return (
                np.asarray(obs["observation"], np.float32),
                np.asarray(obs["achieved_goal"], np.float32),
                np.asarray(obs["desired_goal"], np.float32),
            )
        empty = np.zeros(0, np.float32)
        return np.asarray(obs, np.float32).ravel(), empty, empty

    def reset(self, seed: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        obs, _ = self.env.reset(seed=seed)
        split = self._split(obs)
        self._first_obs = split[0]
        return split

    def step(self, action: np.ndarray) -> StepResult:
        scaled = self._low + (np.clip(action, -1.0, 1.0) + 1.0) * 0.5 * (self._high - self._low)
        obs, reward, terminated, truncated, info = self.env.step(scaled.astype(np.float32))
        o, ag, dg = self._split(obs)
        success = float(info.get("is_success", np.nan))
        # The task's own report, or any of its registered predicates.
        fired = tuple((name, is_unsafe(o, self._first_obs)) for name, is_unsafe in self._unsafe)
        unsafe = bool(info.get("unsafe", False)) or any(f for _, f in fired)
        return StepResult(
            o, ag, dg, float(reward), bool(terminated), bool(truncated), success, unsafe, fired
        )

    def compute_reward(self, achieved_goal: np.ndarray, goal: np.ndarray) -> np.ndarray:
        """Vectorised reward, from the task's own ``compute_reward``."""
        compute_reward = getattr(self.env.unwrapped, "compute_reward")  # noqa: B009
        return np.asarray(compute_reward(achieved_goal, goal, None), np.float32)

    def info(self) -> TaskInfo:
        """The task's shape, once what training needs of it is seen to hold (the checks
        that must step or reset the environment, made here, once per run)."""
        _check_reproducible(self)
        if self.goal_conditioned:
            _check_goal_task(self)
        obs, _, dg = self.reset(TEST_SET_BASE_SEED)
        reward_fn = self.compute_reward if self.goal_conditioned else None
        # Goal tasks in the Fetch convention pay -1 until the goal is reached, then 0;
        # critic targets are then clipped to [-1/(1-gamma), 0] as in the paper.
        reward_range = (-1.0, 0.0) if self.goal_conditioned and _sparse_reward(self) else None
        spec = self.env.spec
        return TaskInfo(
            env_id=self.env_id,
            shape=TaskShape(len(obs), len(dg), self.act_dim, reward_fn, reward_range),
            goal_conditioned=self.goal_conditioned,
            max_episode_steps=spec.max_episode_steps if spec is not None else None,
        )


def _check_reproducible(task: GymTask) -> None:
    first = task.reset(TEST_SET_BASE_SEED)
    again = task.reset(TEST_SET_BASE_SEED)
    if not all(np.array_equal(a, b) for a, b in zip(first, again, strict=True)):
        raise UnknownTaskError(
            f"task '{task.env_id}' gives two initial states for one reset(seed=...); its "
            "fixed test pairs need reset to honour the seed"
        )


def _check_goal_task(task: GymTask) -> None:
    """``compute_reward`` takes batches (one reward per goal), and ``step`` reports
    ``is_success``."""
    _, ag, dg = task.reset(TEST_SET_BASE_SEED)
    batch = 4
    try:
        rewards = task.compute_reward(np.repeat(ag[None], batch, 0), np.repeat(dg[None], batch, 0))
    except Exception as exc:  # the environment's own code
        raise UnknownTaskError(
            f"task '{task.env_id}': compute_reward fails on a batch of {batch} goals "
            f"({type(exc).__name__}: {exc}); HER calls it with arrays of shape (N, goal_dim)"
        ) from None
    if rewards.shape != (batch,):
        raise UnknownTaskError(
            f"task '{task.env_id}': compute_reward gave shape {rewards.shape} for {batch} "
            f"goals, not ({batch},); HER calls it with arrays of shape (N, goal_dim)"
        )
    # On an environment of its own: the run's episodes must not start after this step.
    probe = make_env(task.env_id)
    try:
        probe.reset(seed=TEST_SET_BASE_SEED)
        middle = (task._low + task._high) / 2
        info = probe.step(middle.astype(probe.action_space.dtype))[-1]
    except Exception as exc:  # the environment's own code
        raise UnknownTaskError(f"task '{task.env_id}': step() fails: {exc}") from None
    finally:
        probe.close()
    if "is_success" not in info:
        raise UnknownTaskError(
            f"task '{task.env_id}' reports no info['is_success'] from step(), which the test "
            "success rate is measured by"
        )


def _sparse_reward(task: GymTask) -> bool:
    """True when the task's rewards, probed on random goals, lie in {-1, 0}."""
    rng = np.random.default_rng(0)
    _, ag, dg = task.reset(TEST_SET_BASE_SEED)
    probe = dg + rng.normal(0.0, 0.1, (64, len(dg))).astype(np.float32)
    probe[0] = ag
    rewards = task.compute_reward(np.repeat(ag[None], 64, axis=0), probe)
    return bool(np.all(np.isin(rewards, (-1.0, 0.0))))


def make_env(env_id: str, max_episode_steps: int | None = None) -> gym.Env:
    """``gym.make(env_id)`` with Shepherd's checks: a clear error for unknown ids.

    ``max_episode_steps`` replaces the task's own time limit (None keeps it). The task's
    registry entry may make it step faster (``TaskFamily.speed_up``), never differently.
    """
    try:
        make_known(env_id)
    except TaskModuleError as exc:
        raise UnknownTaskError(f"task '{env_id}': {exc}") from None
    name = gym_id(env_id)
    if name not in gym.registry:
        close = difflib.get_close_matches(name, list(gym.registry), n=3)
        hint = f"; did you mean {', '.join(close)}?" if close else ""
        where = "" if name == env_id else f" (its module registers no gymnasium id '{name}')"
        raise UnknownTaskError(f"unknown task '{env_id}'{where}{hint}")
    try:
        env = gym.make(name, disable_env_checker=True, max_episode_steps=max_episode_steps)
    except Exception as exc:  # a registered id whose dependencies are missing, for example
        raise UnknownTaskError(f"task '{env_id}' could not be created: {exc}") from None
    _check_observation_space(env_id, env.observation_space)
    entry = task_family(env_id)
    if entry is not None and entry.speed_up is not None:
        entry.speed_up(env)
    return env


def _check_observation_space(env_id: str, space: gym.Space) -> None:
    if isinstance(space, gym.spaces.Dict):
        if not set(GOAL_KEYS) <= set(space.spaces):
            raise UnknownTaskError(
                f"task '{env_id}' has a Dict observation without the keys {', '.join(GOAL_KEYS)}"
            )
        flat = [k for k in GOAL_KEYS if not _is_vector(space.spaces[k])]
        if flat:
            raise UnknownTaskError(
                f"task '{env_id}': observation['{flat[0]}'] is not a 1-D Box; Shepherd reads "
                "observations and goals as vectors"
            )
    elif not isinstance(space, gym.spaces.Box):
        raise UnknownTaskError(f"task '{env_id}' has a {type(space).__name__} observation space")


def _is_vector(space: gym.Space) -> bool:
    return isinstance(space, gym.spaces.Box) and len(space.shape) == 1
