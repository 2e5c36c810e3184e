"""RoA estimates for a job: what fitting them needs of the job, and where they are cached.

Each estimator fits, caches and keeps its own estimate (``supervisor.estimators``); this module
gives it the job's side of that, as a ``FitContext``: the cache folder
``$SHEPHERD_CACHE/roa`` (beside Q^G's), the guide's perturbed rollouts that the
data-driven estimates are labelled by, and Q^G with its own cache. Each supervised run
keeps its own copy of its estimate, so a resume never depends on the cache."""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch

from agent.config import TrainConfig
from agent.guide_q import GuideQ
from agent.progress import ROA_CALIBRATION, ProgressFn, no_progress
from agent.rollout import episode_seeds, run_episode
from controllers.guides import Guide
from controllers.protocols import Actor, TaskShape
from controllers.tasks import GymTask
from service.runs.cache import cache_root
from service.runs.guide_q_store import cache_key as guide_q_cache_key
from service.runs.guide_q_store import load_or_fit
from supervisor.estimate import LevelSetEstimate
from supervisor.estimators import model
from supervisor.estimators.model import ModelSupervisorConfig
from supervisor.estimators.model_report import LevelSetReport, LookaheadReport
from supervisor.estimators.registry import CALIBRATION_SEED_OFFSET
from supervisor.estimators.store import Folder
from supervisor.predicted import PredictedLevelSet


def cache_dir() -> Path:
    return cache_root() / "roa"


def load_or_estimate(
    env_id: str, cfg: ModelSupervisorConfig
) -> tuple[LevelSetEstimate, LevelSetReport]:
    """The task's model-based level set and its report (``cache``: hit or miss)."""
    return model.load_or_estimate(env_id, cfg, Folder(cache_dir()))


def load_or_measure_predicted(
    env_id: str, cfg: ModelSupervisorConfig, level_set: LevelSetEstimate
) -> tuple[PredictedLevelSet, LookaheadReport]:
    """The level set looked ahead ``cfg.lookahead`` steps, and its report, cached."""
    return model.load_or_measure_predicted(env_id, cfg, level_set, Folder(cache_dir()))


class PerturbThenGuide:
    """Uniformly random actions for the first ``steps`` calls, then the guide's."""

    def __init__(self, guide: Actor, steps: int, rng: np.random.Generator) -> None:
        self.guide, self.steps, self.rng, self.calls = guide, steps, rng, 0

    def act(self, obs: np.ndarray, goal: np.ndarray) -> np.ndarray:
        self.calls += 1
        action = np.asarray(self.guide.act(obs, goal), np.float32)
        if self.calls <= self.steps:
            return self.rng.uniform(-1.0, 1.0, action.shape).astype(np.float32)
        return action


def perturbed_states(
    task: GymTask,
    guide: Actor,
    seed: int,
    episodes: int,
    perturb_steps: int,
    first: int = 0,
    on_progress: ProgressFn = no_progress,
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """``(obs, goal, recovered)``, one state per episode ``first .. first + episodes - 1``:
    each guide rollout starts with up to ``perturb_steps`` random actions, and the state
    at the handover is labelled recovered when the episode ends in success without
    entering the unsafe set from there on. Episode ``i`` depends on ``seed`` and ``i`` only.
    ``on_progress`` hears of each episode (``ROA_CALIBRATION``)."""
    states, goals, labels = [], [], []
    on_progress(ROA_CALIBRATION, 0, episodes)
    for i in range(first, first + episodes):
        reset_seed, rng = episode_seeds(seed + CALIBRATION_SEED_OFFSET, i)
        k = int(rng.integers(0, perturb_steps + 1))
        e = run_episode(task, PerturbThenGuide(guide, k, rng), episode_id=i, reset_seed=reset_seed)
        k = min(k, len(e) - 1)
        states.append(e.obs[k])
        goals.append(e.desired_goal[k])
        labels.append(e.success == 1.0 and not e.unsafe[k:].any())
        on_progress(ROA_CALIBRATION, i - first + 1, episodes)
    return np.stack(states), np.stack(goals), np.array(labels, bool)


@dataclass(frozen=True)
class JobFitContext:
    """A job's ``FitContext``: its task, seed and Q^G settings, the built-in guide, and
    where the fit's progress goes."""

    cfg: TrainConfig
    task: GymTask
    shape: TaskShape
    guide: Guide
    progress: ProgressFn = no_progress

    @property
    def env_id(self) -> str:
        return self.cfg.task

    @property
    def seed(self) -> int:
        return self.cfg.seed

    @property
    def cache(self) -> Folder:
        return Folder(cache_dir())

    def labelled_states(
        self, episodes: int, perturb_steps: int
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        return perturbed_states(
            self.task,
            self.guide,
            self.cfg.seed,
            episodes,
            perturb_steps,
            on_progress=self.progress,
        )

    def guide_value(self, run_copy: Path | None) -> GuideQ:
        if run_copy is not None and run_copy.exists():
            stored = torch.load(run_copy, weights_only=False)
            return GuideQ.from_state_dict(stored, self.cfg, self.shape)
        guide_q, _ = load_or_fit(self.cfg, self.task, self.shape, self.guide, self.progress)
        return guide_q

    def guide_value_key(self) -> str:
        return guide_q_cache_key(self.cfg, self.guide)

    def keep_guide_value(self, value: Any, path: Path) -> None:
        torch.save(value.state_dict(), path)
