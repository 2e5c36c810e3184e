"""Tasks a user brings by import path: ``tests.controllers.reach_target:ReachTarget-v0``.

Importing this module registers a tiny goal-conditioned environment with gymnasium (a
point in the plane that must reach a target) and its family, with a guide, in Shepherd's
task registry, as a user's own module would. The other ids here each lack one thing that
Shepherd needs of a task, for the errors that name it.
"""

from __future__ import annotations

from typing import Any

import gymnasium as gym
import numpy as np

from controllers.registry import TaskFamily, register_task

MODULE = __name__
TOLERANCE = 0.1
STEP = 0.25


class ReachTarget(gym.Env):
    """A point in [-1, 1]^2 that moves by up to ``STEP`` a step towards a goal; reward 0
    within ``TOLERANCE`` of it, else -1 (the Fetch convention)."""

    def __init__(self) -> None:
        box = gym.spaces.Box(-2.0, 2.0, (2,), np.float32)
        self.observation_space = gym.spaces.Dict(
            {"observation": box, "achieved_goal": box, "desired_goal": box}
        )
        self.action_space = gym.spaces.Box(-1.0, 1.0, (2,), np.float32)
        self.x = np.zeros(2, np.float32)
        self.goal = np.zeros(2, np.float32)

    def _obs(self) -> dict[str, np.ndarray]:
        return {
            "observation": self.x.copy(),
            "achieved_goal": self.x.copy(),
            "desired_goal": self.goal.copy(),
        }

    def reset(self, *, seed: int | None = None, options: Any = None) -> tuple[dict, dict]:
        super().reset(seed=seed)
        self.x = self.np_random.uniform(-0.5, 0.5, 2).astype(np.float32)
        self.goal = self.np_random.uniform(-0.9, 0.9, 2).astype(np.float32)
        return self._obs(), {}

    def step(self, action: np.ndarray) -> tuple[dict, float, bool, bool, dict]:
        self.x = np.clip(self.x + STEP * np.clip(action, -1.0, 1.0), -2.0, 2.0).astype(np.float32)
        obs = self._obs()
        reward = float(self.compute_reward(obs["achieved_goal"], obs["desired_goal"], None))
        return obs, reward, False, False, {"is_success": float(reward == 0.0)}

    def compute_reward(self, achieved: np.ndarray, desired: np.ndarray, info: Any) -> np.ndarray:
        far = np.linalg.norm(np.asarray(achieved) - np.asarray(desired), axis=-1) > TOLERANCE
        return -far.astype(np.float32)


def towards_the_target(obs: np.ndarray, goal: np.ndarray) -> np.ndarray:
    return np.clip((goal - obs[:, :2]) / STEP, -1.0, 1.0)


class WithoutComputeReward(ReachTarget):
    compute_reward = None  # type: ignore[assignment]

    def step(self, action: np.ndarray) -> tuple[dict, float, bool, bool, dict]:
        self.x = self.x + STEP * np.clip(action, -1.0, 1.0)
        return self._obs(), -1.0, False, False, {"is_success": 0.0}


class OneRewardOnly(ReachTarget):
    """``compute_reward`` of one pair of goals, not of a batch."""

    def compute_reward(self, achieved: np.ndarray, desired: np.ndarray, info: Any) -> np.ndarray:
        return np.float32(-float(np.linalg.norm(achieved - desired) > TOLERANCE))  # type: ignore[return-value]


class WithoutSuccess(ReachTarget):
    def step(self, action: np.ndarray) -> tuple[dict, float, bool, bool, dict]:
        obs, reward, terminated, truncated, _ = super().step(action)
        return obs, reward, terminated, truncated, {}


class Unseeded(ReachTarget):
    """Ignores the reset seed: no fixed test pairs."""

    def reset(self, *, seed: int | None = None, options: Any = None) -> tuple[dict, dict]:
        return super().reset(seed=None)


LACKING = {
    "NoComputeReward-v0": (WithoutComputeReward, "no compute_reward"),
    "OneRewardOnly-v0": (OneRewardOnly, "compute_reward gave shape ()"),
    "NoSuccess-v0": (WithoutSuccess, "no info['is_success']"),
    "Unseeded-v0": (Unseeded, "reset to honour the seed"),
}
"""Ids registered here with what each lacks, and a phrase of the error that names it."""

gym.register("ReachTarget-v0", entry_point=ReachTarget, max_episode_steps=20)
for _env_id, (_env, _) in LACKING.items():
    gym.register(_env_id, entry_point=_env, max_episode_steps=20)
register_task(
    TaskFamily("ReachTarget", ("ReachTarget-v0",), lambda: None, guide=towards_the_target)
)
