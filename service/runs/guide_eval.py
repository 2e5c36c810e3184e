"""A guide on its task's fixed test set: the number every guided method starts from."""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import asdict, dataclass, field
from typing import Any

import numpy as np

from agent.episode import Episode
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
    unsafe_episodes: int = 0
    """Test pairs where any unsafe predicate fired (or the environment reported one)."""
    unsafe_by: dict[str, int] = field(default_factory=dict)
    """Per unsafe predicate, by its name, the test pairs where it fired."""

    def describe_safety(self) -> str:
        per = ", ".join(f"{name} {n}" for name, n in self.unsafe_by.items())
        return f"unsafe in {self.unsafe_episodes} of {self.episodes}" + (f" ({per})" if per else "")

    def to_json(self) -> dict[str, Any]:
        return asdict(self)

    @classmethod
    def from_json(cls, data: dict[str, Any]) -> GuideReport:
        return cls(**{k: data[k] for k in cls.__dataclass_fields__ if k in data})


def evaluate_guide(
    task: GymTask,
    guide: Guide,
    episodes: int = 100,
    gamma: float = 0.98,
    on_episode: Callable[[], None] | None = None,
) -> GuideReport:
    """The guide alone on the first ``episodes`` test pairs; ``on_episode`` is called
    after each (a progress bar)."""
    runs = []
    for i, seed in enumerate(fixed_test_seeds(episodes)):
        runs.append(run_episode(task, guide, episode_id=-1 - i, reset_seed=seed))
        if on_episode is not None:
            on_episode()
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
        unsafe_episodes=int(sum(e.violated for e in runs)),
        unsafe_by=_violations_by_name(runs),
    )


def _violations_by_name(runs: list[Episode]) -> dict[str, int]:
    counts: dict[str, int] = {}
    for e in runs:
        for name, fired in e.violated_by().items():
            counts[name] = counts.get(name, 0) + int(fired)
    return counts
