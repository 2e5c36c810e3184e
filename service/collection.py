"""Collectors: who runs the episode loop for the learner.

``LocalCollector`` runs it in this process. Simulator workers over Zenoh will offer
the same two verbs, so the training loop cannot tell them apart.
"""

from __future__ import annotations

from agent.config import ExplorationConfig
from agent.episode import Episode
from agent.policy import PolicySnapshot
from agent.rollout import episode_seeds, run_episode
from controllers.tasks import GymTask, fixed_test_seeds


class LocalCollector:
    def __init__(
        self, task: GymTask, run_seed: int, exploration: ExplorationConfig, test_set_size: int = 100
    ) -> None:
        self.task = task
        self.run_seed = run_seed
        self.exploration = exploration
        self.test_seeds = fixed_test_seeds(test_set_size)

    def collect(
        self, policy: PolicySnapshot, first_episode_id: int, min_steps: int
    ) -> list[Episode]:
        episodes: list[Episode] = []
        steps = 0
        while steps < min_steps:
            episode_id = first_episode_id + len(episodes)
            reset_seed, rng = episode_seeds(self.run_seed, episode_id)
            episode = run_episode(
                self.task,
                policy,
                episode_id=episode_id,
                reset_seed=reset_seed,
                policy_version=policy.version,
                exploration=self.exploration,
                rng=rng,
            )
            episodes.append(episode)
            steps += len(episode)
        return episodes

    def evaluate(self, policy: PolicySnapshot) -> list[Episode]:
        return [
            run_episode(
                self.task, policy, episode_id=-1 - i, reset_seed=seed, policy_version=policy.version
            )
            for i, seed in enumerate(self.test_seeds)
        ]
