"""A task added from this file alone: a point on a line that must reach a goal.

The environment, its guide and its unsafe predicate are defined here, registered with
gymnasium and with Shepherd's task registry, and then evaluated and trained through the
project's own code, touching no project file.
"""

from __future__ import annotations

import json
from typing import Any

import gymnasium as gym
import numpy as np
import pytest

from agent.rollout import run_episode
from controllers.guides import resolve_guide
from controllers.registry import TaskFamily, register_task, unregister_task
from controllers.tasks import GymTask, fixed_test_seeds
from service.runs.compose import start_run
from service.runs.guide_eval import evaluate_guide
from supervisor.models import NoModelError, model_problem
from tests.conftest import tiny_config

FAMILY = "ShepherdToyLine"
ENV_ID = f"{FAMILY}-v0"
EDGE = 1.0
"""The line ends at +-EDGE: past it the point has fallen off."""
STEP = 0.3
"""How far action 1 moves the point."""
TOLERANCE = 0.05


class PointOnALine(gym.Env):
    """Start in [-0.5, 0.5], goal in [-0.9, 0.9]; reward 0 within tolerance, else -1."""

    def __init__(self) -> None:
        box = gym.spaces.Box(-np.inf, np.inf, (1,), np.float32)
        self.observation_space = gym.spaces.Dict(
            {"observation": box, "achieved_goal": box, "desired_goal": box}
        )
        self.action_space = gym.spaces.Box(-1.0, 1.0, (1,), np.float32)
        self.x, self.goal = 0.0, 0.0

    def _obs(self) -> dict[str, np.ndarray]:
        x = np.array([self.x], np.float32)
        return {"observation": x, "achieved_goal": x, "desired_goal": np.float32([self.goal])}

    def reset(self, *, seed: int | None = None, options: Any = None) -> tuple[dict, dict]:
        super().reset(seed=seed)
        self.x = float(self.np_random.uniform(-0.5, 0.5))
        self.goal = float(self.np_random.uniform(-0.9, 0.9))
        return self._obs(), {}

    def step(self, action: np.ndarray) -> tuple[dict, float, bool, bool, dict]:
        self.x += STEP * float(np.clip(action[0], -1.0, 1.0))
        obs = self._obs()
        reward = float(self.compute_reward(obs["achieved_goal"], obs["desired_goal"], None))
        return obs, reward, False, False, {"is_success": float(reward == 0.0)}

    def compute_reward(self, achieved: np.ndarray, desired: np.ndarray, info: Any) -> np.ndarray:
        far = np.abs(np.asarray(achieved) - np.asarray(desired))[..., 0] > TOLERANCE
        return -far.astype(np.float32)


def towards_the_goal(obs: np.ndarray, goal: np.ndarray) -> np.ndarray:
    """Covers the distance in one step once within reach, never overshooting."""
    return np.clip((goal - obs[:, :1]) / STEP, -1.0, 1.0)


def off_the_line(obs: np.ndarray, first_obs: np.ndarray) -> bool:
    return bool(abs(obs[0]) > EDGE)


@pytest.fixture
def toy_task():
    registrations = []

    def register_envs() -> None:
        registrations.append(ENV_ID)
        gym.register(ENV_ID, entry_point=PointOnALine, max_episode_steps=20)

    entry = TaskFamily(
        FAMILY,
        (ENV_ID,),
        register_envs,
        guide=towards_the_goal,
        unsafe={"off the line": off_the_line},
    )
    register_task(entry)
    yield registrations
    unregister_task(FAMILY)
    gym.registry.pop(ENV_ID, None)


def test_the_toy_guide_is_the_built_in_one_and_reaches_every_goal(toy_task):
    task = GymTask(ENV_ID)
    guide = resolve_guide(ENV_ID)
    report = evaluate_guide(task, guide, 10)
    assert report.guide == FAMILY and report.success_rate == 1.0
    # The guide stays on the line: the predicate counts none of its steps.
    episodes = [run_episode(task, guide, episode_id=0, reset_seed=s) for s in fixed_test_seeds(10)]
    assert not any(e.violated for e in episodes)
    GymTask(ENV_ID)
    assert toy_task == [ENV_ID]  # registered once, when the first task was made


def test_the_toy_predicate_counts_the_steps_off_the_line(toy_task):
    task = GymTask(ENV_ID)
    task.reset(fixed_test_seeds(1)[0])
    flags = [task.step(np.ones(1, np.float32)).unsafe for _ in range(8)]
    # From at most 0.5, 0.3 a step: over the edge by the third step, and it stays off.
    assert flags[0] is False and all(flags[3:])


def test_a_run_on_the_toy_task_counts_its_safety_violations(tmp_path, toy_task):
    cfg = tiny_config(task=ENV_ID, method="linear")  # the toy guide in the BC loss
    trainer, _ = start_run(tmp_path / "run", cfg)
    trainer.train()
    trainer.close()
    rows = [json.loads(line) for line in (tmp_path / "run" / "metrics.jsonl").open()]
    train = [r for r in rows if r["kind"] == "train"]
    assert train[-1]["episodes"] == 400 // 20
    assert all(r["bc_loss"] > 0.0 for r in train if r["gradient_steps"] > 0)
    # Exploring episodes fall off the line; only the toy predicate can say so (the
    # environment reports nothing unsafe itself).
    assert 0 < train[-1]["safety_violations_total"] < 400 // 20


def test_the_toy_task_has_no_model(toy_task):
    with pytest.raises(NoModelError, match=r"tasks with one: CartPoleGoal-v0\)"):
        model_problem(ENV_ID)
