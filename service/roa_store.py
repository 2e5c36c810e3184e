"""RoA estimates for a job: estimated once per (task model and guide, estimator settings), cached.

The model-based level set, the threshold of the value estimate, and the classifier
estimate (its report and weights). As for Q^G, the cache lives in ``$SHEPHERD_CACHE/roa``
under a key hashed from everything the estimate depends on, and each supervised run keeps
its own copy (``roa.json``, and the weights), so a resume never depends on the cache."""

from __future__ import annotations

import hashlib
import json
import os
import time
from dataclasses import asdict
from pathlib import Path
from typing import Any

import numpy as np

from agent.config import SupervisorConfig, TrainConfig
from agent.guide_q import GuideQ
from agent.rollout import episode_seeds, run_episode
from controllers.guides import Guide
from controllers.protocols import Actor
from controllers.tasks import GymTask
from service.guide_q_store import cache_dir as guide_q_cache_dir
from service.guide_q_store import cache_key as guide_q_cache_key
from supervisor.classifier import (
    ClassifierEstimate,
    ClassifierSettings,
    LogisticMLP,
    fit_classifier,
)
from supervisor.estimate import LevelSetEstimate, measure
from supervisor.lyapunov import EstimateError, LyapunovSettings, estimate_level_set
from supervisor.models import model_problem
from supervisor.predicted import PredictedLevelSet, measure_predicted
from supervisor.value import calibrate_threshold

ESTIMATE_VERSION = 1
"""Raised whenever the estimator's code changes what it computes."""


def cache_dir() -> Path:
    return guide_q_cache_dir().parent / "roa"


def settings_of(cfg: SupervisorConfig) -> LyapunovSettings:
    return LyapunovSettings(
        starts=cfg.starts,
        check_samples=cfg.check_samples,
        conservatism_samples=cfg.conservatism_samples,
    )


def cache_key(env_id: str, fingerprint: str, settings: LyapunovSettings) -> str:
    depends_on = {
        "task": env_id,
        "model_and_guide": fingerprint,
        "settings": asdict(settings),
        "version": ESTIMATE_VERSION,
    }
    return hashlib.sha256(json.dumps(depends_on, sort_keys=True).encode()).hexdigest()[:20]


def load_or_estimate(env_id: str, cfg: SupervisorConfig) -> tuple[LevelSetEstimate, dict[str, Any]]:
    """The task's model-based estimate and its report (``cache``: hit or miss)."""
    problem = model_problem(env_id)  # NoModelError for tasks without a model
    settings = settings_of(cfg)
    path = cache_dir() / f"{cache_key(env_id, problem.fingerprint, settings)}.json"
    if path.exists():
        stored = json.loads(path.read_text())
        return LevelSetEstimate.from_json(stored["estimate"]), {
            **stored["report"],
            "cache": "hit",
            "cache_path": str(path),
        }
    estimate, report = estimate_level_set(problem, settings)
    data = {"estimate": estimate.to_json(), "report": asdict(report)}
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_suffix(f".{os.getpid()}.tmp")
    tmp.write_text(json.dumps(data, indent=2))
    os.replace(tmp, path)
    return estimate, {**data["report"], "cache": "miss", "cache_path": str(path)}


def load_or_measure_predicted(
    env_id: str, cfg: SupervisorConfig, level_set: LevelSetEstimate
) -> tuple[PredictedLevelSet, dict[str, Any]]:
    """The level set looked ahead ``cfg.lookahead`` steps, and its report against the
    simulator (``measure_predicted``), cached beside the level set it extends."""
    problem = model_problem(env_id)
    predicted = PredictedLevelSet.of(problem, level_set, cfg.lookahead)
    key = cache_key(env_id, problem.fingerprint, settings_of(cfg))
    path = cache_dir() / f"{key}-lookahead-{cfg.lookahead}.json"
    if path.exists():
        return predicted, {**json.loads(path.read_text()), "cache": "hit"}
    report = measure_predicted(problem, predicted, samples=cfg.conservatism_samples)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_suffix(f".{os.getpid()}.tmp")
    tmp.write_text(json.dumps(report, indent=2))
    os.replace(tmp, path)
    return predicted, {**report, "cache": "miss"}


CALIBRATION_SEED_OFFSET = 9_191_919
"""Calibration episodes are seeded apart from training and Q^G's data."""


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
    task: GymTask, guide: Actor, seed: int, episodes: int, perturb_steps: int, first: int = 0
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """``(obs, goal, recovered)``, one state per episode ``first .. first + episodes - 1``:
    each guide rollout starts with up to ``perturb_steps`` random actions, and the state
    at the handover is labelled recovered when the episode ends in success without
    entering the unsafe set from there on. Episode ``i`` depends on ``seed`` and ``i`` only."""
    states, goals, labels = [], [], []
    for i in range(first, first + episodes):
        reset_seed, rng = episode_seeds(seed + CALIBRATION_SEED_OFFSET, i)
        k = int(rng.integers(0, perturb_steps + 1))
        e = run_episode(task, PerturbThenGuide(guide, k, rng), episode_id=i, reset_seed=reset_seed)
        k = min(k, len(e) - 1)
        states.append(e.obs[k])
        goals.append(e.desired_goal[k])
        labels.append(e.success == 1.0 and not e.unsafe[k:].any())
    return np.stack(states), np.stack(goals), np.array(labels, bool)


def calibration_key(cfg: TrainConfig, guide: Guide) -> str:
    sc = cfg.supervisor
    depends_on = {
        "guide_q": guide_q_cache_key(cfg, guide),
        "precision": sc.value_precision,
        "episodes": sc.calibration_episodes,
        "perturb_steps": sc.perturb_steps,
        "version": ESTIMATE_VERSION,
    }
    return hashlib.sha256(json.dumps(depends_on, sort_keys=True).encode()).hexdigest()[:20]


def calibrate_value(
    cfg: TrainConfig, task: GymTask, guide: Guide, guide_q: GuideQ
) -> dict[str, Any]:
    """The value threshold from guide rollouts that start with random actions: each
    rollout's state at the handover is labelled recovered when the episode ends in
    success without entering the unsafe set. Cached by Q^G's key and the settings."""
    sc = cfg.supervisor
    path = cache_dir() / f"value-{calibration_key(cfg, guide)}.json"
    if path.exists():
        return {**json.loads(path.read_text()), "cache": "hit", "cache_path": str(path)}
    started = time.perf_counter()
    obs, goal, labels = perturbed_states(task, guide, cfg.seed, sc.calibration_episodes,
                                         sc.perturb_steps)  # fmt: skip
    action = np.asarray(guide.act(obs, goal), np.float32)
    values = np.asarray(guide_q.q(obs, goal, action), np.float64)
    try:
        calibration = calibrate_threshold(values, labels, sc.value_precision)
    except ValueError as exc:
        raise EstimateError(f"value estimate for {cfg.task}: {exc}") from None
    report = {
        **asdict(calibration),
        "episodes": sc.calibration_episodes,
        "seconds": round(time.perf_counter() - started, 1),
    }
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_suffix(f".{os.getpid()}.tmp")
    tmp.write_text(json.dumps(report, indent=2))
    os.replace(tmp, path)
    return {**report, "cache": "miss", "cache_path": str(path)}


EVALUATION_SHARE = 0.2
"""Share of the classifier's episodes held out of its fit and its threshold, for the report."""


def classifier_settings(cfg: SupervisorConfig) -> ClassifierSettings:
    return ClassifierSettings(hidden=cfg.classifier_hidden, epochs=cfg.classifier_epochs)


def classifier_key(cfg: TrainConfig, guide: Guide) -> str:
    sc = cfg.supervisor
    depends_on = {
        "task": cfg.task,
        "guide": guide.name,
        "proficiency": asdict(guide.proficiency),
        "seed": cfg.seed,
        "precision": sc.value_precision,
        "episodes": sc.classifier_episodes,
        "perturb_steps": sc.perturb_steps,
        "settings": asdict(classifier_settings(sc)),
        "version": ESTIMATE_VERSION,
    }
    return hashlib.sha256(json.dumps(depends_on, sort_keys=True).encode()).hexdigest()[:20]


def save_classifier(path: Path, net: LogisticMLP) -> None:
    tmp = path.with_suffix(f".{os.getpid()}.tmp.npz")
    arrays: dict[str, Any] = net.to_arrays()  # Any: savez's keywords include a bool
    np.savez(tmp, **arrays)
    os.replace(tmp, path)


def load_classifier(path: Path) -> LogisticMLP:
    with np.load(path, allow_pickle=False) as data:
        return LogisticMLP.from_arrays({k: data[k] for k in data.files})


def calibrate_classifier(
    cfg: TrainConfig, task: GymTask, guide: Guide
) -> tuple[ClassifierEstimate, dict[str, Any]]:
    """The classifier estimate and its report, from ``classifier_episodes`` perturbed guide
    rollouts: ``EVALUATION_SHARE`` of them held out, the rest split by ``fit_classifier``
    between the network's fit and its threshold. Cached (report and weights) by the task,
    the guide, the seed and the settings."""
    sc = cfg.supervisor
    key = classifier_key(cfg, guide)
    report_path = cache_dir() / f"classifier-{key}.json"
    weights_path = cache_dir() / f"classifier-{key}.npz"
    if report_path.exists() and weights_path.exists():
        report = json.loads(report_path.read_text())
        estimate = ClassifierEstimate(load_classifier(weights_path), report["threshold"])
        return estimate, {**report, "cache": "hit", "cache_path": str(report_path)}
    started = time.perf_counter()
    obs, goal, labels = perturbed_states(task, guide, cfg.seed, sc.classifier_episodes,
                                         sc.perturb_steps)  # fmt: skip
    gathered = time.perf_counter()
    order = np.random.default_rng([cfg.seed, CALIBRATION_SEED_OFFSET]).permutation(len(labels))
    n_eval = round(EVALUATION_SHARE * len(labels))
    held, train = order[:n_eval], order[n_eval:]
    try:
        estimate, fit = fit_classifier(obs[train], goal[train], labels[train],
                                       precision=sc.value_precision, seed=cfg.seed,
                                       settings=classifier_settings(sc))  # fmt: skip
    except ValueError as exc:
        raise EstimateError(f"classifier estimate for {cfg.task}: {exc}") from None
    held_out = measure(estimate.margin(obs[held], goal[held]), labels[held])
    report = {
        **asdict(fit.calibration),
        "fit_states": fit.fit_states,
        "threshold_states": fit.threshold_states,
        "fit_loss": fit.final_loss,
        "fit_accuracy": fit.fit_accuracy,
        "held_out": asdict(held_out),
        "episodes": sc.classifier_episodes,
        "gather_seconds": round(gathered - started, 1),
        "fit_seconds": round(time.perf_counter() - gathered, 1),
    }
    cache_dir().mkdir(parents=True, exist_ok=True)
    save_classifier(weights_path, estimate.net)
    tmp = report_path.with_suffix(f".{os.getpid()}.tmp")
    tmp.write_text(json.dumps(report, indent=2))
    os.replace(tmp, report_path)
    return estimate, {**report, "cache": "miss", "cache_path": str(report_path)}
