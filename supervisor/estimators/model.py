"""The estimator 'model': a Lyapunov level set of the task's symbolic model, certified by
IPOPT and checked in simulation, looked ahead ``lookahead`` guide steps on the model
(``supervisor.lyapunov``, ``supervisor.predicted``); its settings, ``ModelSupervisorConfig``.

Cached in ``$SHEPHERD_CACHE/roa/KEY.json`` (the level set) and ``KEY-lookahead-H.json``
(its lookahead's report) under a hash of the task, the model and guide constants, and the
settings; a run keeps both in its ``roa.json``."""

from __future__ import annotations

import hashlib
import json
from dataclasses import asdict
from pathlib import Path
from typing import Any, Literal

import numpy as np
from pydantic import Field

from agent.progress import ROA_CALIBRATION, ROA_FIT, ProgressFn, no_progress
from agent.supervisor_config import SupervisorConfig
from controllers.guides import Guide
from supervisor.estimate import LevelSetEstimate, RoAEstimate
from supervisor.estimators.model_report import LevelSetReport, LookaheadReport, ModelReport
from supervisor.estimators.registry import (
    DEFAULT_TAKEOVER_MARGIN,
    ESTIMATE_VERSION,
    FitContext,
    Fitted,
    stored_record,
)
from supervisor.estimators.store import Fit, Folder
from supervisor.estimators.wire import finite, number
from supervisor.lyapunov import EstimateError, LyapunovSettings, estimate_level_set
from supervisor.predicted import PredictedLevelSet, measure_predicted

MAX_LOOKAHEAD = 1000
"""The longest ``supervisor.lookahead``, and what a worker accepts: the prediction is built
as one casadi expression, which a larger number would make a worker spend long building."""
PREDICTED_TAKEOVER_MARGIN = 0.1
"""For the looked-ahead estimate judging actions: a margin of 0 after the action is
exactly what the model certifies; 0.1 leaves room for the model's error."""
_LEVEL_SET_KEYS = {"p", "level", "goal_to_state", "wrap_dims"}


class ModelSupervisorConfig(SupervisorConfig):
    """'model': a Lyapunov level set of the task's symbolic model, looked ahead on it."""

    summary = (
        "a Lyapunov level set from the task's symbolic model, certified by IPOPT and checked "
        "in simulation (tasks with a model: CartPoleGoal-v0)."
    )

    estimator: Literal["model"] = "model"
    lookahead: int = Field(
        100,
        ge=0,
        le=MAX_LOOKAHEAD,
        description="'model' only: guide steps the estimate looks ahead on the task's model. "
        "A state is inside when the guide, from it, stays in the safe box and ends inside the "
        "certified level set; the learner's proposed action is judged by the margin of the "
        "state it leads to, and the guide takes over only when that one is below the takeover "
        "margin (default then 0.1, for the model's error). 0: the level set alone, and the "
        "state judged, with its certified one-step takeover margin.",
    )
    starts: int = Field(24, ge=1, description="IPOPT starts for the level set's certificate.")
    check_samples: int = Field(
        200, ge=1, description="States inside the level set simulated to check it."
    )
    conservatism_samples: int = Field(
        600, ge=1, description="States in a box around the estimate simulated for its report."
    )

    def cannot_judge_action(self) -> str | None:
        if self.lookahead == 0:
            return (
                "the level set alone (lookahead 0) cannot judge actions; give it a "
                "lookahead, or set judge=state"
            )
        return None

    def judges_action_by_default(self) -> bool:
        return self.lookahead > 0

    @classmethod
    def json_schema_rules(cls, schema: dict[str, Any]) -> None:
        super().json_schema_rules(schema)
        # cannot_judge_action: judge 'action' with lookahead 0 is refused.
        schema["not"] = {
            "required": ["lookahead", "judge"],
            "properties": {"lookahead": {"const": 0}, "judge": {"const": "action"}},
        }


def lyapunov_settings(cfg: ModelSupervisorConfig) -> LyapunovSettings:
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


def load_or_estimate(
    env_id: str, cfg: ModelSupervisorConfig, cache: Folder, on_progress: ProgressFn = no_progress
) -> tuple[LevelSetEstimate, LevelSetReport]:
    """The task's certified level set and its report, from ``cache`` or estimated there
    (one ``ROA_CALIBRATION`` fit for ``on_progress``)."""
    from supervisor.models import model_problem

    problem = model_problem(env_id)  # NoModelError for tasks without a model
    settings = lyapunov_settings(cfg)
    name = f"{cache_key(env_id, problem.fingerprint, settings)}.json"
    path = str(cache.file(name))

    def load(stored: dict[str, Any], _: Any) -> tuple[LevelSetEstimate, LevelSetReport]:
        report = LevelSetReport.from_json({**stored["report"], "cache": "hit", "cache_path": path})
        return LevelSetEstimate.from_json(stored["estimate"]), report

    def fit() -> Fit[tuple[LevelSetEstimate, LevelSetReport]]:
        on_progress(ROA_CALIBRATION, 0, 1)
        estimate, fitted = estimate_level_set(problem, settings)
        on_progress(ROA_CALIBRATION, 1, 1)
        record = {"estimate": estimate.to_json(), "report": asdict(fitted)}
        return (estimate, LevelSetReport(fitted, "miss", path)), record, []

    return cache.cached(name, load, fit)


def load_or_measure_predicted(
    env_id: str,
    cfg: ModelSupervisorConfig,
    level_set: LevelSetEstimate,
    cache: Folder,
    on_progress: ProgressFn = no_progress,
) -> tuple[PredictedLevelSet, LookaheadReport]:
    """The level set looked ahead ``cfg.lookahead`` steps, and its report against the
    simulator (``measure_predicted``, one ``ROA_FIT`` for ``on_progress``), cached beside
    the level set it extends."""
    from supervisor.models import model_problem

    problem = model_problem(env_id)
    predicted = PredictedLevelSet.of(problem, level_set, cfg.lookahead)
    key = cache_key(env_id, problem.fingerprint, lyapunov_settings(cfg))

    def load(stored: dict[str, Any], _: Any) -> tuple[PredictedLevelSet, LookaheadReport]:
        return predicted, LookaheadReport.from_json({**stored, "cache": "hit"})

    def fit() -> Fit[tuple[PredictedLevelSet, LookaheadReport]]:
        on_progress(ROA_FIT, 0, 1)
        measured = measure_predicted(problem, predicted, samples=cfg.conservatism_samples)
        on_progress(ROA_FIT, 1, 1)
        return (predicted, LookaheadReport.from_json({**measured, "cache": "miss"})), measured, []

    return cache.cached(f"{key}-lookahead-{cfg.lookahead}.json", load, fit)


class ModelKind:
    name = "model"
    settings = ModelSupervisorConfig
    wire_fields = frozenset({"level_set", "lookahead"})

    def check_task(self, env_id: str) -> None:
        """A task without a symbolic model: NoModelError, naming the tasks with one."""
        from supervisor.models import model_problem

        model_problem(env_id)

    def check_fallback(self, env_id: str, guide: Guide) -> None:
        """The level set is certified for the closed loop of the task's model under its
        built-in guide, stated symbolically: another controller has no such statement, so
        its estimate is one of the data-driven ones."""
        from controllers.guides import resolve_guide

        if guide.fn is not resolve_guide(env_id).fn or not guide.proficiency.is_perfect:
            raise EstimateError(
                f"supervisor.estimator 'model' certifies {env_id}'s built-in guide, whose "
                f"closed loop its model states, not guide {guide.name}; supervise your own "
                "guide with supervisor.estimator=risk, value, classifier or simulator"
            )

    def load_or_fit(
        self, ctx: FitContext, settings: ModelSupervisorConfig, run_dir: Path | None
    ) -> Fitted:
        record = stored_record(run_dir)
        if record is None:
            level_set, level_report = load_or_estimate(
                ctx.env_id, settings, ctx.cache, ctx.progress
            )
            report = ModelReport(level_set.to_json(), level_report)
        else:
            report = ModelReport.from_json(record)
        estimate: LevelSetEstimate | PredictedLevelSet
        estimate = LevelSetEstimate.from_json(report.estimate)
        if settings.lookahead == 0:
            certified = report.level_set.takeover_margin
            default = DEFAULT_TAKEOVER_MARGIN if certified is None else certified
            return Fitted(estimate, report, default)
        if report.lookahead is not None:  # the run's own: no cache needed
            from supervisor.models import model_problem

            estimate = PredictedLevelSet.of(model_problem(ctx.env_id), estimate, settings.lookahead)
        else:
            estimate, lookahead = load_or_measure_predicted(
                ctx.env_id, settings, estimate, ctx.cache, ctx.progress
            )
            report = ModelReport(report.estimate, report.level_set, lookahead)
        # The level set's certified margin is of the level set alone, judged by the state.
        judging = settings.judges_action
        default = PREDICTED_TAKEOVER_MARGIN if judging else DEFAULT_TAKEOVER_MARGIN
        return Fitted(estimate, report, default)

    def describe(
        self, estimate: RoAEstimate, env_id: str, guide: Guide
    ) -> tuple[dict[str, Any], dict[str, np.ndarray]] | None:
        if isinstance(estimate, LevelSetEstimate):
            return {"level_set": estimate.to_json(), "lookahead": 0}, {}
        if isinstance(estimate, PredictedLevelSet):
            return {"level_set": estimate.level_set.to_json(), "lookahead": estimate.horizon}, {}
        return None

    def check_wire(
        self, fields: dict[str, Any], arrays: dict[str, np.ndarray], judge_action: bool
    ) -> dict[str, Any]:
        if arrays:
            raise ValueError("a 'model' spec carries no arrays")
        level_set = _check_level_set(fields["level_set"])
        lookahead = _check_lookahead(fields["lookahead"], judge_action)
        return {"level_set": level_set, "lookahead": lookahead}

    def rebuild(
        self, fields: dict[str, Any], arrays: dict[str, np.ndarray], env_id: str, guide: Guide
    ) -> RoAEstimate:
        level_set = LevelSetEstimate.from_json(fields["level_set"])
        if fields["lookahead"] == 0:
            return level_set
        from supervisor.models import model_problem

        return PredictedLevelSet.of(model_problem(env_id), level_set, fields["lookahead"])

    def prepare_worker(self) -> None:
        pass

    def read_report(self, record: dict[str, Any]) -> ModelReport:
        return ModelReport.from_json(record)


MODEL = ModelKind()


def _check_lookahead(lookahead: Any, judge_action: bool) -> int:
    if not isinstance(lookahead, int) or isinstance(lookahead, bool):
        raise ValueError(f"lookahead {lookahead!r} is not a whole number of steps")
    if not 0 <= lookahead <= MAX_LOOKAHEAD:
        raise ValueError(f"lookahead {lookahead} is not in 0..{MAX_LOOKAHEAD}")
    if judge_action and lookahead == 0:
        raise ValueError("a 'model' spec with lookahead 0 cannot judge actions")
    return lookahead


def _matrix(value: Any, name: str, columns: int | None = None) -> np.ndarray:
    """A rectangular list of lists of finite numbers (strictly: no strings, no booleans)."""
    rows = value if isinstance(value, list) else None
    if rows is None or not all(isinstance(r, list) for r in rows):
        raise ValueError(f"level_set.{name} is not a list of rows")
    width = len(rows[0]) if rows else columns
    if any(len(r) != width for r in rows) or not all(finite(x) for r in rows for x in r):
        raise ValueError(f"level_set.{name} is not a rectangular matrix of finite numbers")
    return np.array(rows, np.float64).reshape(len(rows), width or 0)


def _check_level_set(data: Any) -> dict[str, Any]:
    if not isinstance(data, dict) or set(data) != _LEVEL_SET_KEYS:
        raise ValueError(f"level_set must be an object with {sorted(_LEVEL_SET_KEYS)}")
    p = _matrix(data["p"], "p")
    n = p.shape[1]
    if p.shape != (n, n) or n == 0:
        raise ValueError(f"level_set.p has shape {p.shape}, not square")
    goal_to_state = _matrix(data["goal_to_state"], "goal_to_state", columns=n)
    if goal_to_state.shape[1] != n:
        raise ValueError(f"level_set.goal_to_state has {goal_to_state.shape[1]} columns, not {n}")
    level = number(data, "level")
    if not level > 0:
        raise ValueError(f"level_set.level {level} is not positive")
    dims = data["wrap_dims"]
    if not isinstance(dims, list) or not all(
        isinstance(d, int) and not isinstance(d, bool) and 0 <= d < n for d in dims
    ):
        raise ValueError(f"level_set.wrap_dims {dims!r} is not a list of state dimensions")
    return data
