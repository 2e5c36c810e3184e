"""Jobs: the one code path from a job spec to a finished run.

The CLI's ``shepherd train`` calls it directly; the REST service will call it from a
job process. Both build the same ``TrainConfig``.
"""

from __future__ import annotations

import json
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import torch

from agent.config import ConfigError, TrainConfig
from agent.guide_q import GuideQ
from agent.run_dir import RunDirectory, RunDirError
from agent.training import Progress, Trainer
from controllers.guides import Guide, Proficiency, resolve_guide
from controllers.protocols import TaskShape
from controllers.tasks import GymTask
from service.collection import LocalCollector, ProcessCollector
from service.guide_q_store import load_or_fit
from service.protocol import EpisodeDims
from service.roa_store import (
    calibrate_classifier,
    calibrate_value,
    load_classifier,
    load_or_estimate,
    load_or_measure_predicted,
    save_classifier,
)
from service.supervisor_spec import spec_of
from service.zenoh_collection import WorkerOptions, ZenohCollector
from supervisor.classifier import ClassifierEstimate, LogisticMLP
from supervisor.estimate import LevelSetEstimate
from supervisor.models import model_problem
from supervisor.predicted import PredictedLevelSet
from supervisor.takeover import GuideSupervisor, TakeoverRule
from supervisor.value import ValueEstimate

DEFAULT_JOB: dict[str, Any] = {
    "task": "FetchReach-v4",
    "steps": 10_000,
    "schedule": {"eval_every": 2_000, "checkpoint_every": 2_000},
}
"""The embedded default: a short unguided run on FetchReach that ends with a success
rate in about two minutes on two cores."""


class ResumeMismatchError(RunDirError):
    """A resume asked for settings that differ from the stored run's."""


def flatten(data: dict[str, Any], prefix: str = "") -> dict[str, Any]:
    flat: dict[str, Any] = {}
    for key, value in data.items():
        if isinstance(value, dict):
            flat.update(flatten(value, f"{prefix}{key}."))
        else:
            flat[f"{prefix}{key}"] = value
    return flat


def resolve_resume(stored: TrainConfig, requested: dict[str, Any]) -> TrainConfig:
    """The stored config, with ``steps`` raised if asked; any other difference is an error."""
    wanted = stored.with_overrides(requested)  # unknown or invalid settings fail here
    before, after = flatten(stored.model_dump()), flatten(wanted.model_dump())
    mismatches = [
        f"{key}={after[key]!r} (the run has {before[key]!r})"
        for key in after
        if key != "steps" and after[key] != before[key]
    ]
    if mismatches:
        raise ResumeMismatchError("resume disagrees with the stored run: " + ", ".join(mismatches))
    return wanted


def _guide_q_for(
    run: RunDirectory, cfg: TrainConfig, task: GymTask, shape: TaskShape, guide: Guide | None
) -> GuideQ:
    """The run's own copy of Q^G, or one from the cache (fitted there if need be)."""
    path = run.path / "guide_q.pt"
    if path.exists():
        return GuideQ.from_state_dict(torch.load(path, weights_only=False), cfg, shape)
    assert guide is not None
    guide_q, report = load_or_fit(cfg, task, shape, guide)
    torch.save(guide_q.state_dict(), path)
    (run.path / "guide_q.json").write_text(json.dumps(report, indent=2))
    return guide_q


DEFAULT_TAKEOVER_MARGIN = 0.2
"""For estimates that certify none (the value and classifier estimates)."""
PREDICTED_TAKEOVER_MARGIN = 0.1
"""For the looked-ahead model estimate, which judges actions: a margin of 0 after the
action is exactly what the model certifies; 0.1 leaves room for the model's error."""


@dataclass
class SupervisorParts:
    """The run's supervisor and what its run directory keeps of it."""

    supervisor: GuideSupervisor
    roa: dict[str, Any]
    """``roa.json``: the estimate (or the value threshold) and its report."""
    guide_q: GuideQ | None = None
    """The value estimate's Q^G (``supervisor_guide_q.pt``)."""
    classifier: LogisticMLP | None = None
    """The classifier estimate's network (``supervisor_classifier.npz``)."""


CLASSIFIER_FILE = "supervisor_classifier.npz"


def _supervisor_for(
    run_path: Path | None, cfg: TrainConfig, task: GymTask, shape: TaskShape
) -> SupervisorParts:
    """The run's supervisor: the task's built-in guide, undegraded (the one the estimate
    is of), behind the run's own copy of the estimate or one from the cache."""
    sc = cfg.supervisor
    guide = resolve_guide(cfg.task)
    roa_path = None if run_path is None else run_path / "roa.json"
    stored = json.loads(roa_path.read_text()) if roa_path and roa_path.exists() else None
    guide_q = None
    net = None
    estimate: LevelSetEstimate | PredictedLevelSet | ValueEstimate | ClassifierEstimate
    if sc.estimator == "model":
        if stored is None:
            level_set, report = load_or_estimate(cfg.task, sc)
            stored = {"estimator": "model", "estimate": level_set.to_json(), "report": report}
        estimate = LevelSetEstimate.from_json(stored["estimate"])
        if sc.lookahead > 0 and "lookahead" in stored:  # the run's own: no cache needed
            estimate = PredictedLevelSet.of(model_problem(cfg.task), estimate, sc.lookahead)
        elif sc.lookahead > 0:
            estimate, stored["lookahead"] = load_or_measure_predicted(cfg.task, sc, estimate)
    elif sc.estimator == "classifier":
        net_path = None if run_path is None else run_path / CLASSIFIER_FILE
        if stored is not None and net_path is not None and net_path.exists():
            estimate = ClassifierEstimate(load_classifier(net_path), stored["report"]["threshold"])
        else:
            estimate, report = calibrate_classifier(cfg, task, guide)
            stored = {"estimator": "classifier", "report": report}
        net = estimate.net
    else:
        qg_path = None if run_path is None else run_path / "supervisor_guide_q.pt"
        if qg_path is not None and qg_path.exists():
            guide_q = GuideQ.from_state_dict(torch.load(qg_path, weights_only=False), cfg, shape)
        else:
            guide_q, _ = load_or_fit(cfg, task, shape, guide)
        if stored is None:
            stored = {"estimator": "value", "report": calibrate_value(cfg, task, guide, guide_q)}
        estimate = ValueEstimate(guide_q, guide, stored["report"]["threshold"])
    judge_action = sc.judges_action  # the config refused the estimates that cannot
    takeover = sc.takeover_margin
    if takeover is None and isinstance(estimate, PredictedLevelSet):
        # The level set's certified margin is of the level set alone, judged by the state.
        takeover = PREDICTED_TAKEOVER_MARGIN if judge_action else DEFAULT_TAKEOVER_MARGIN
    elif takeover is None:
        certified = stored["report"].get("takeover_margin")
        takeover = DEFAULT_TAKEOVER_MARGIN if certified is None else certified
    if takeover >= sc.release_margin:
        raise ConfigError(
            f"supervisor.release_margin: {sc.release_margin} is not above the takeover margin "
            f"{takeover:.3f}; raise it"
        )
    rule = TakeoverRule(takeover, sc.release_margin, judge_action)
    return SupervisorParts(GuideSupervisor(estimate, guide, rule), stored, guide_q, net)


def _keep_supervisor(run_path: Path, parts: SupervisorParts) -> None:
    """The run's own copy of its estimate, written once: a resume reads these."""
    if not (run_path / "roa.json").exists():
        (run_path / "roa.json").write_text(json.dumps(parts.roa, indent=2))
    qg_path = run_path / "supervisor_guide_q.pt"
    if parts.guide_q is not None and not qg_path.exists():
        torch.save(parts.guide_q.state_dict(), qg_path)
    if parts.classifier is not None and not (run_path / CLASSIFIER_FILE).exists():
        save_classifier(run_path / CLASSIFIER_FILE, parts.classifier)


def _collector_for(
    cfg: TrainConfig,
    task: GymTask,
    info: Any,
    run: RunDirectory,
    workers: WorkerOptions | None,
    supervisor: GuideSupervisor | None,
) -> LocalCollector | ProcessCollector | ZenohCollector:
    """In this process, in one child (overlap), or on simulator workers over Zenoh."""
    in_eval = cfg.supervisor.in_evaluation
    if workers is not None:
        # Workers collect while this process trains, so with --overlap they serve as
        # the overlapped collector too.
        return ZenohCollector(
            cfg.task,
            cfg.seed,
            cfg.exploration,
            EpisodeDims(info.shape.obs_dim, info.shape.goal_dim, info.shape.act_dim),
            workers,
            test_set_size=cfg.schedule.test_set_size,
            episode_steps_hint=info.max_episode_steps,
            work_dir=run.path / "workers",
            # Workers rebuild the supervisor from its description: nothing from the
            # network is unpickled.
            supervisor=None if supervisor is None else spec_of(supervisor, cfg.task),
            supervise_evaluation=in_eval,
        )
    if cfg.schedule.overlap:
        return ProcessCollector(
            cfg.task,
            cfg.seed,
            cfg.exploration,
            cfg.schedule.test_set_size,
            supervisor=supervisor,
            supervise_evaluation=in_eval,
        )
    return LocalCollector(
        task, cfg.seed, cfg.exploration, cfg.schedule.test_set_size, supervisor, in_eval
    )


def start_run(
    run_dir: Path,
    cfg: TrainConfig | None = None,
    *,
    resume: bool = False,
    overrides: dict[str, Any] | None = None,
    on_progress: Callable[[Progress], None] | None = None,
    workers: WorkerOptions | None = None,
) -> tuple[Trainer, bool]:
    """Build the trainer of a new or resumed run. Nothing is written before every check
    has passed, so a bad request leaves an existing run directory as it was.

    With ``workers``, episodes are collected by simulator workers over Zenoh (local
    processes, remote machines, or both); the results are those of local collection."""
    if resume:
        run = RunDirectory.open(run_dir)
        cfg = resolve_resume(run.load_config(), dict(overrides or {}))
    else:
        if cfg is None:
            raise ConfigError("a new run needs a config")
        run = RunDirectory(run_dir)
    task = GymTask(cfg.task)
    info = task.info()
    guide = None
    if cfg.method != "none":
        g = cfg.guidance
        guide = resolve_guide(
            cfg.task, g.guide, Proficiency(g.gain_scale, g.noise_std, g.random_prob)
        )
    parts = None
    if cfg.supervisor.enabled:
        # Built before the run directory is written: a task without a model fails here.
        parts = _supervisor_for(run.path if resume else None, cfg, task, info.shape)
    if not resume:
        run = RunDirectory.create(run_dir, cfg)
    elif cfg != run.load_config():
        run.write_config(cfg)
    if parts is not None:
        _keep_supervisor(run.path, parts)
    supervisor = None if parts is None else parts.supervisor
    guide_q = _guide_q_for(run, cfg, task, info.shape, guide) if cfg.uses_guide_q else None
    # Started last, so that no check above can leave a collector process behind.
    collector = _collector_for(cfg, task, info, run, workers, supervisor)
    try:
        trainer = Trainer(cfg, info.shape, collector, run, on_progress, guide, guide_q)
        resumed = trainer.resume() if resume else False
    except BaseException:
        collector.close()
        raise
    return trainer, resumed
