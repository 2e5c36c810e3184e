"""Jobs: the one code path from a job spec to a finished run.

``shepherd train`` calls it, whether a user runs it or the REST service starts it as a
job process (and the experiment grid as a cell): all build the same ``TrainConfig``.
"""

from __future__ import annotations

import contextlib
import json
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import torch

from agent.config import ConfigError, TrainConfig
from agent.episode import Episode
from agent.guide_q import GuideQ
from agent.progress import ProgressFn, no_progress
from agent.run_dir import RunDirectory, RunDirError
from agent.training import LearnsOnline, Progress, Trainer, use_threads
from controllers.guides import Guide, import_path
from controllers.protocols import TaskShape
from controllers.tasks import GymTask
from service.runs.cache import use_compile_cache
from service.runs.collection import LocalCollector, ProcessCollector
from service.runs.guide_check import check_guides
from service.runs.guide_q_store import load_or_fit
from service.runs.roa_store import JobFitContext
from service.runs.run_guides import RunGuides, fallback_guide, run_guides
from service.transport.checks import EpisodeDims
from service.transport.collector import WorkerOptions, ZenohCollector
from service.transport.supervisor_spec import spec_of
from supervisor.estimators import Fitted, estimator_kind, precheck
from supervisor.takeover import GuideSupervisor, TakeoverRule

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
        # A setting only one side has is another estimator's: the estimator differs too.
        # td3_update changes how a step is computed, not what is learned: either resumes;
        # tensorboard only whether the rows are mirrored as event files.
        if key not in ("steps", "td3_update", "tensorboard")
        and key in before
        and after[key] != before[key]
    ]
    if mismatches:
        raise ResumeMismatchError("resume disagrees with the stored run: " + ", ".join(mismatches))
    return wanted


def _guide_q_for(
    run: RunDirectory,
    cfg: TrainConfig,
    task: GymTask,
    shape: TaskShape,
    guide: Guide | None,
    on_phase: ProgressFn,
) -> GuideQ:
    """The run's own copy of Q^G, or one from the cache (fitted there if need be)."""
    path = run.path / "guide_q.pt"
    if path.exists():
        return GuideQ.from_state_dict(torch.load(path, weights_only=False), cfg, shape)
    assert guide is not None
    guide_q, report = load_or_fit(cfg, task, shape, guide, on_phase)
    torch.save(guide_q.state_dict(), path)
    (run.path / "guide_q.json").write_text(json.dumps(report.to_json(), indent=2))
    return guide_q


@dataclass
class SupervisorParts:
    """The run's supervisor and what its run directory keeps of it."""

    supervisor: GuideSupervisor
    fitted: Fitted
    """The estimate, its report (``roa.json``) and the files the run keeps beside it."""


def supervisor_for(
    run_path: Path | None,
    cfg: TrainConfig,
    task: GymTask,
    shape: TaskShape,
    on_phase: ProgressFn,
    fallback: Guide | None = None,
) -> SupervisorParts:
    """The run's supervisor: its fallback guide (``RunGuides.fallback``: the run's own, or
    the task's built-in; resolved from ``cfg`` where not given), undegraded, behind the
    run's own copy of an estimate of that guide or one from the cache."""
    sc = cfg.supervisor
    # Only the fallback: an evaluation's supervisor has no use for the imitated guide.
    guide = fallback_guide(cfg) if fallback is None else fallback
    kind = estimator_kind(sc.estimator)
    fitted = kind.load_or_fit(JobFitContext(cfg, task, shape, guide, on_phase), sc, run_path)
    takeover = fitted.default_takeover_margin if sc.takeover_margin is None else sc.takeover_margin
    if takeover >= sc.release_margin:
        raise ConfigError(
            f"supervisor.release_margin: {sc.release_margin} is not above the takeover margin "
            f"{takeover:.3f}; raise it"
        )
    # The config refused the estimates that cannot judge what it asks them to.
    rule = TakeoverRule(takeover, sc.release_margin, sc.judges_action)
    return SupervisorParts(GuideSupervisor(fitted.estimate, guide, rule), fitted)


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


@dataclass
class PublishedOnline:
    """An estimate that learns online, on simulator workers: after each update (and a
    resume) its new description goes to the collector, which sends it with the next
    rounds, as it sends a new policy."""

    estimate: LearnsOnline
    supervisor: GuideSupervisor
    collector: ZenohCollector
    env_id: str

    def update_online(self, episodes: list[Episode], env_steps: int) -> dict[str, float]:
        row = self.estimate.update_online(episodes, env_steps)
        self.collector.update_supervisor(spec_of(self.supervisor, self.env_id))
        return row

    def online_state(self) -> dict[str, Any]:
        return self.estimate.online_state()

    def load_online_state(self, state: dict[str, Any]) -> None:
        self.estimate.load_online_state(state)
        self.collector.update_supervisor(spec_of(self.supervisor, self.env_id))


def _online_for(
    parts: SupervisorParts | None,
    collector: LocalCollector | ProcessCollector | ZenohCollector,
    env_id: str,
) -> LearnsOnline | None:
    """The run's estimate where it learns online and its updates reach the supervisor: in
    this process, or on workers by the rounds' descriptions. An overlapped collector's
    child judges with the estimate it was given at its start: no updates."""
    estimate = None if parts is None else parts.fitted.estimate
    if parts is None or not isinstance(estimate, LearnsOnline):
        return None
    if isinstance(collector, ZenohCollector):
        return PublishedOnline(estimate, parts.supervisor, collector, env_id)
    return estimate if isinstance(collector, LocalCollector) else None


def start_run(
    run_dir: Path,
    cfg: TrainConfig | None = None,
    *,
    resume: bool = False,
    overrides: dict[str, Any] | None = None,
    on_progress: Callable[[Progress], None] | None = None,
    workers: WorkerOptions | None = None,
    on_phase: ProgressFn = no_progress,
    guides: RunGuides | None = None,
) -> tuple[Trainer, bool]:
    """Build the trainer of a new or resumed run. Nothing is written before every check
    has passed, so a bad request leaves an existing run directory as it was. The fits
    before training (Q^G, the RoA estimate) report their phases to ``on_phase``.

    With ``workers``, episodes are collected by simulator workers over Zenoh (local
    processes, remote machines, or both); the results are those of local collection.

    ``guides`` gives the run's guides as objects, for a program that builds them in code
    (in this process; simulator workers need a fallback they can import, and a resume
    rebuilds the guides the config names); by default they are those the config names.

    The run is held (``RunDirectory.hold``) from the moment it is opened or created until
    the trainer is closed, so a second trainer on the same directory is refused."""
    with contextlib.ExitStack() as on_failure:  # undone unless the trainer is built
        if resume:
            run = RunDirectory.open(run_dir)
            run.hold()  # before the stored run is read: one that still trains is refused
            on_failure.callback(run.release)
            cfg = resolve_resume(run.load_config(), dict(overrides or {}))
        else:
            if cfg is None:
                raise ConfigError("a new run needs a config")
            run = RunDirectory(run_dir)
        use_threads(cfg.torch_threads)  # the fits below run on the run's own thread count too
        if cfg.td3_update == "compiled":
            use_compile_cache()
        task = GymTask(cfg.task)
        info = task.info()
        # The run's guides, once: everything below is handed these, never the task id.
        guides = run_guides(cfg) if guides is None else guides
        guide = guides.imitated
        if guides.fallback is not None:
            # Before anything is run or fitted: a task or fallback the estimator cannot serve.
            precheck(cfg.supervisor.estimator, cfg.task, guides.fallback)
            if workers is not None:  # workers import the fallback by its path
                import_path(guides.fallback, cfg.task)
        if not resume:  # each guide alone on the test set, once; refuses an unsafe one
            check_guides(cfg, task, guides, on_phase=on_phase)
        parts = None
        if guides.fallback is not None:
            # Built before the run directory is written: margins that contradict the
            # estimate fail here.
            run_path = run.path if resume else None
            parts = supervisor_for(run_path, cfg, task, info.shape, on_phase, guides.fallback)
        if not resume:
            run = RunDirectory.create(run_dir, cfg)
            run.hold()
            on_failure.callback(run.release)
        elif cfg != run.load_config():
            run.write_config(cfg)
        if parts is not None:
            parts.fitted.keep(run.path)
        supervisor = None if parts is None else parts.supervisor
        guide_q = (
            _guide_q_for(run, cfg, task, info.shape, guide, on_phase) if cfg.uses_guide_q else None
        )
        # Started last, so that no check above can leave a collector process behind.
        collector = _collector_for(cfg, task, info, run, workers, supervisor)
        on_failure.callback(collector.close)
        online = _online_for(parts, collector, cfg.task)
        trainer = Trainer(cfg, info.shape, collector, run, on_progress, guide, guide_q, online)
        resumed = trainer.resume() if resume else False
        on_failure.pop_all()
    return trainer, resumed
