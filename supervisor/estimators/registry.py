"""The RoA estimators by name: each one object that the rest of the code asks about it.

An ``EstimatorKind`` has its settings (its ``supervisor`` section, a subclass of
``agent.supervisor_config.SupervisorConfig`` defined beside it), fits or loads its
estimate for a run (with its cache key), describes it to a simulator worker and rebuilds
it from that description, says through its settings whether it can judge actions, and
reads its report back from a run directory for people. ``register_estimator`` adds one
with its settings; nothing outside the entries branches on an estimator's name.

Fitting may need what only a job has (the task's simulator, Q^G and its cache): the job
passes it in as a ``FitContext``, so this package never imports the service.
"""

from __future__ import annotations

import json
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Protocol, TypeVar

import numpy as np

from agent.progress import ProgressFn
from agent.supervisor_config import (
    SupervisorConfig,
    register_supervisor_settings,
    unregister_supervisor_settings,
)
from controllers.guides import Guide
from controllers.registry import unsafe_predicates
from supervisor.estimate import RoAEstimate
from supervisor.estimators.store import Folder
from supervisor.value_estimate import GuideValue

ESTIMATE_VERSION = 1
"""In every estimate's cache key: raised whenever an estimator's code changes what it
computes."""
DEFAULT_TAKEOVER_MARGIN = 0.2
"""For estimates that certify none (the value and classifier estimates)."""
CALIBRATION_SEED_OFFSET = 9_191_919
"""Labelled states are seeded apart from training and Q^G's data (``FitContext``)."""
ROA_FILE = "roa.json"
"""A supervised run's own copy of its estimate's record (``RoAReport.to_json``)."""


def labels_key(env_id: str) -> dict[str, Any]:
    """What the labels of perturbed guide rollouts depend on beyond the settings: the task's
    unsafe predicates by name (a rollout that enters one is not recovered). Empty for a task
    with none, so that its cache keys stay as they were before predicates had names."""
    names = sorted(unsafe_predicates(env_id))
    return {"unsafe_predicates": names} if names else {}


SHARED_WIRE_FIELDS = frozenset(
    {"estimator", "takeover_margin", "release_margin", "judge_action", "guide", "guide_proficiency"}
)
"""The header fields of every supervisor spec (``service.transport.supervisor_spec``)."""


class RoAReport(Protocol):
    """What an estimate's record says, typed: ``roa.json`` is ``to_json()``."""

    def describe(self) -> str:
        """For people: the lines ``shepherd train`` prints when a supervised run starts."""
        ...

    def to_json(self) -> dict[str, Any]: ...


class FitContext(Protocol):
    """What fitting an estimate for a job may need beyond its settings."""

    @property
    def env_id(self) -> str: ...

    @property
    def seed(self) -> int: ...

    @property
    def guide(self) -> Guide:
        """The task's built-in guide, undegraded: the closed loop the estimate is of."""
        ...

    @property
    def cache(self) -> Folder:
        """``$SHEPHERD_CACHE/roa``."""
        ...

    def labelled_states(
        self, episodes: int, perturb_steps: int
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """``(obs, goal, recovered)``, one state per guide rollout that starts with up to
        ``perturb_steps`` random actions, seeded by ``seed + CALIBRATION_SEED_OFFSET``."""
        ...

    def guide_value(self, run_copy: Path | None) -> GuideValue:
        """Q^G of the built-in guide: from ``run_copy`` where it exists, else the cache's
        (fitted there if need be)."""
        ...

    def guide_value_key(self) -> str:
        """The cache key of that Q^G."""
        ...

    def keep_guide_value(self, value: Any, path: Path) -> None: ...

    @property
    def progress(self) -> ProgressFn:
        """Where a fit reports its phases (``agent.progress``): ``labelled_states`` and
        ``guide_value`` report their own; an estimator reports the fits it runs itself."""
        ...


@dataclass(frozen=True)
class RunFile:
    """A file beside ``roa.json`` that a run keeps of its estimate, written once."""

    name: str
    write: Callable[[Path], None]


@dataclass(frozen=True)
class Fitted:
    """A run's estimate: what the supervisor uses and what the run directory keeps."""

    estimate: RoAEstimate
    report: RoAReport
    default_takeover_margin: float
    """The takeover margin when ``supervisor.takeover_margin`` is None."""
    files: tuple[RunFile, ...] = ()

    def keep(self, run_dir: Path) -> None:
        """The run's own copy, written once: a resume reads it, never the cache."""
        if not (run_dir / ROA_FILE).exists():
            (run_dir / ROA_FILE).write_text(json.dumps(self.report.to_json(), indent=2))
        for file in self.files:
            if not (run_dir / file.name).exists():
                file.write(run_dir / file.name)


def stored_record(run_dir: Path | None) -> dict[str, Any] | None:
    """The run's ``roa.json``, when it is resumed and has one."""
    path = None if run_dir is None else run_dir / ROA_FILE
    return json.loads(path.read_text()) if path is not None and path.exists() else None


S = TypeVar("S", bound=SupervisorConfig)
"""An estimator's settings class: what its ``load_or_fit`` is handed."""


class EstimatorKind(Protocol[S]):
    """One RoA estimator: its settings, its fit, its wire description and its report."""

    @property
    def name(self) -> str: ...

    @property
    def settings(self) -> type[S]:
        """Its ``supervisor`` section: the settings it reads, and whether and by default
        what it judges (``cannot_judge_action``, ``judges_action``)."""
        ...

    @property
    def wire_fields(self) -> frozenset[str]:
        """The header fields of its description beside ``SHARED_WIRE_FIELDS``."""
        ...

    def load_or_fit(self, ctx: FitContext, settings: S, run_dir: Path | None) -> Fitted:
        """The run's estimate: its own copy in ``run_dir`` (a resume), else the cache's,
        else fitted and cached. ``settings`` are of its own class: a run's section is the
        class its ``estimator`` names, registered with the estimator."""
        ...

    def describe(
        self, estimate: RoAEstimate, env_id: str, guide: Guide
    ) -> tuple[dict[str, Any], dict[str, np.ndarray]] | None:
        """``(fields, arrays)`` a worker rebuilds ``estimate`` from (plain numbers and raw
        arrays, never pickles); None when ``estimate`` is not of this kind."""
        ...

    def check_wire(
        self, fields: dict[str, Any], arrays: dict[str, np.ndarray], judge_action: bool
    ) -> dict[str, Any]:
        """The received fields, checked (ValueError names what is wrong)."""
        ...

    def rebuild(
        self, fields: dict[str, Any], arrays: dict[str, np.ndarray], env_id: str, guide: Guide
    ) -> RoAEstimate:
        """The estimate of checked fields and arrays, around the task's built-in guide."""
        ...

    def prepare_worker(self) -> None:
        """Run once in a worker process after it rebuilt an estimate of this kind."""
        ...

    def read_report(self, record: dict[str, Any]) -> RoAReport:
        """The typed report of a ``roa.json`` of this kind."""
        ...


ESTIMATORS: dict[str, EstimatorKind[Any]] = {}


def register_estimator(kind: EstimatorKind[S]) -> EstimatorKind[S]:
    """Add ``kind`` under ``kind.name``, and its settings (``agent.supervisor_config``'s
    registry) as the ``supervisor`` section of a config that names it."""
    if kind.settings.model_fields["estimator"].default != kind.name:
        raise ValueError(f"the settings of estimator '{kind.name}' name another estimator")
    if kind.name in ESTIMATORS and ESTIMATORS[kind.name] is not kind:
        raise ValueError(f"estimator '{kind.name}' is registered already")
    register_supervisor_settings(kind.settings)
    ESTIMATORS[kind.name] = kind
    return kind


def unregister_estimator(name: str) -> None:
    """Remove an estimator and its settings (a test's toy entry); unknown names raise
    KeyError."""
    del ESTIMATORS[name]
    unregister_supervisor_settings(name)


def estimator_kind(name: str) -> EstimatorKind[Any]:
    if name not in ESTIMATORS:
        raise ValueError(f"estimator {name!r} is not one of {', '.join(ESTIMATORS)}")
    return ESTIMATORS[name]


def precheck(name: str, env_id: str, fallback: Guide | None = None) -> None:
    """An estimator's cheap checks of a task and of the guide that falls back, before a
    run judges its guides or fits anything (a kind may define ``check_task(env_id)`` and
    ``check_fallback(env_id, guide)``; most need neither): a task or a guide the estimator
    cannot serve fails in one line at once."""
    kind = estimator_kind(name)
    check = getattr(kind, "check_task", None)
    if check is not None:
        check(env_id)
    check_guide = getattr(kind, "check_fallback", None)
    if check_guide is not None and fallback is not None:
        check_guide(env_id, fallback)


def roa_report(record: dict[str, Any]) -> RoAReport:
    """The typed report of a run's ``roa.json``, by the estimator it names."""
    return estimator_kind(record.get("estimator", "")).read_report(record)
