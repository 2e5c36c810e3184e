"""A guide on its task's fixed test set: the number every guided method starts from."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from agent.rollout import run_episode
from controllers.guides import Guide
from controllers.tasks import GymTask, fixed_test_seeds


@dataclass(frozen=True)
class GuideReport:
    task: str
    guide: str
    episodes: int
    success_rate: float
    mean_return: float
    discounted_return: float
    """Mean of sum_t gamma^t r_t from the initial states, over the task's time limit. V^G(s0)
    predicts the return past the limit; Q^G's quality report runs the guide that far."""


def evaluate_guide(
    task: GymTask, guide: Guide, episodes: int = 100, gamma: float = 0.98
) -> GuideReport:
    runs = [
        run_episode(task, guide, episode_id=-1 - i, reset_seed=seed)
        for i, seed in enumerate(fixed_test_seeds(episodes))
    ]
    discounts = [gamma ** np.arange(len(e)) for e in runs]
    return GuideReport(
        task=task.env_id,
        guide=guide.name,
        episodes=episodes,
        success_rate=float(np.mean([e.success for e in runs])),
        mean_return=float(np.mean([e.total_reward for e in runs])),
        discounted_return=float(
            np.mean([d @ e.rewards for d, e in zip(discounts, runs, strict=True)])
        ),
    )
