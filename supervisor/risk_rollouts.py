"""Perturbed guide rollouts, the risk critic's first data: the guide, with random, noisy or
learner-like actions for a few steps from a random step on, then the guide again, so that
the violations that bad actions cause (and those the guide causes itself) are in the data.

Three kinds of perturbation, a third of the rollouts each: uniformly random actions (a
random walk of the gripper), the guide's action with Gaussian noise (small mistakes near
the guide's path), and one random action held for the whole perturbation with that noise
on it: what an untrained actor does (its tanh output barely changes from one state to
the next, so with exploration noise it drives the arm steadily one way).

Episode ``i`` depends only on the seed and ``i``: a fit and its held-out rollouts are
reproducible wherever they run.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from agent.episode import Episode
from agent.rollout import episode_seeds, run_episode
from controllers.protocols import Actor, ArrayEnv

RISK_SEED_OFFSET = 7_171_717
"""The risk critic's rollouts are seeded apart from training, Q^G's data and the other
estimates' labelled states."""
HELD_OUT_FIRST = 1_000_000
"""Held-out rollouts are numbered from here: never the same as the fit's."""


@dataclass(frozen=True)
class Perturbation:
    """Where a rollout's perturbation lies and what it is."""

    start: int
    length: int
    kind: str
    """'uniform', 'noisy' (the guide's action with noise) or 'held' (one random action,
    with noise)."""

    @property
    def end(self) -> int:
        """The first step the guide acts unperturbed again."""
        return self.start + self.length

    @classmethod
    def draw(cls, rng: np.random.Generator, latest_start: int, longest: int) -> Perturbation:
        start = int(rng.integers(0, latest_start + 1))
        kind = KINDS[int(rng.integers(0, len(KINDS)))]
        return cls(start, int(rng.integers(1, longest + 1)), kind)


KINDS = ("uniform", "noisy", "held")


class PerturbedGuide:
    """The guide, except on the steps of its ``Perturbation``."""

    def __init__(
        self, guide: Actor, p: Perturbation, noise_std: float, rng: np.random.Generator
    ) -> None:
        self.guide, self.p, self.noise_std, self.rng = guide, p, noise_std, rng
        self.step = 0
        self.held: np.ndarray | None = None

    def act(self, obs: np.ndarray, goal: np.ndarray) -> np.ndarray:
        action = np.asarray(self.guide.act(obs, goal), np.float32)
        t, self.step = self.step, self.step + 1
        if not self.p.start <= t < self.p.end:
            return action
        if self.p.kind == "uniform":
            return self.rng.uniform(-1.0, 1.0, action.shape).astype(np.float32)
        if self.p.kind == "held":
            if self.held is None:
                self.held = self.rng.uniform(-1.0, 1.0, action.shape).astype(np.float32)
            action = self.held
        noisy = action + self.noise_std * self.rng.standard_normal(action.shape)
        return np.clip(noisy, -1.0, 1.0).astype(np.float32)


@dataclass(frozen=True)
class RolloutPlan:
    """How the rollouts are perturbed (``RiskSupervisorConfig``'s ``risk_perturb_*``)."""

    latest_start: int
    longest: int
    noise_std: float


def perturbed_rollout(
    env: ArrayEnv, guide: Actor, seed: int, episode_id: int, plan: RolloutPlan
) -> tuple[Episode, int]:
    """Rollout ``episode_id`` and the step from which the guide acted unperturbed."""
    reset_seed, rng = episode_seeds(seed + RISK_SEED_OFFSET, episode_id)
    p = Perturbation.draw(rng, plan.latest_start, plan.longest)
    actor = PerturbedGuide(guide, p, plan.noise_std, rng)
    episode = run_episode(env, actor, episode_id=episode_id, reset_seed=reset_seed)
    return episode, min(p.end, len(episode))


def rollouts_for_steps(
    env: ArrayEnv,
    guide: Actor,
    seed: int,
    min_steps: int,
    plan: RolloutPlan,
    on_steps: Callable[[int], object] | None = None,
) -> list[Episode]:
    """Rollouts ``0, 1, ...`` until they hold at least ``min_steps`` env steps;
    ``on_steps`` hears each one's length (a progress bar)."""
    episodes: list[Episode] = []
    steps = 0
    while steps < min_steps:
        episode, _ = perturbed_rollout(env, guide, seed, len(episodes), plan)
        episodes.append(episode)
        steps += len(episode)
        if on_steps is not None:
            on_steps(len(episode))
    return episodes


def held_out_rollouts(
    env: ArrayEnv,
    guide: Actor,
    seed: int,
    count: int,
    plan: RolloutPlan,
    on_steps: Callable[[int], object] | None = None,
) -> tuple[list[Episode], list[int]]:
    """``count`` rollouts numbered from ``HELD_OUT_FIRST``, and where the guide took over."""
    episodes, guide_from = [], []
    for i in range(count):
        episode, k = perturbed_rollout(env, guide, seed, HELD_OUT_FIRST + i, plan)
        episodes.append(episode)
        guide_from.append(k)
        if on_steps is not None:
            on_steps(1)
    return episodes, guide_from
