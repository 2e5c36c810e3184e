"""The estimator 'value': the guide's value ``V^G = Q^G(s, a_G)`` above a threshold
calibrated on perturbed guide rollouts (``supervisor.value_estimate``); its settings,
``ValueSupervisorConfig``, and what it shares with the classifier's
(``PerturbedRolloutsConfig``).

Q^G is the job's (fitted as for qfilter, with its cache); the run keeps it in
``supervisor_guide_q.pt``. The calibration is cached in ``$SHEPHERD_CACHE/roa/value-KEY.json``
under Q^G's key and the settings. Workers receive Q^G as raw arrays."""

from __future__ import annotations

import hashlib
import json
import time
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any, Literal

import numpy as np
from pydantic import Field

from agent.supervisor_config import SupervisorConfig
from controllers.guides import Guide
from supervisor.estimate import RoAEstimate
from supervisor.estimators.registry import (
    DEFAULT_TAKEOVER_MARGIN,
    ESTIMATE_VERSION,
    FitContext,
    Fitted,
    RunFile,
    labels_key,
    stored_record,
)
from supervisor.estimators.store import Fit
from supervisor.estimators.wire import check_network, number
from supervisor.lyapunov import EstimateError
from supervisor.value_estimate import Calibration, GuideValue, ValueEstimate, calibrate_threshold

GUIDE_Q_FILE = "supervisor_guide_q.pt"


class PerturbedRolloutsConfig(SupervisorConfig):
    """What the data-driven estimates share: states labelled by perturbed guide rollouts."""

    value_precision: float = Field(
        0.9,
        gt=0.0,
        le=1.0,
        description="'value' and 'classifier': the guide must recover at least this share of "
        "the calibration states inside the estimate (above its threshold).",
    )
    perturb_steps: int = Field(
        20,
        ge=0,
        description="'value' and 'classifier': each calibration episode starts with up to "
        "this many uniformly random actions before the guide takes over.",
    )


class ValueSupervisorConfig(PerturbedRolloutsConfig):
    """'value': the guide's value V^G above a calibrated threshold."""

    summary = (
        "for tasks without a model, the guide's value V^G = Q^G(s, a_G) above a threshold "
        "calibrated on guide rollouts from perturbed states (Q^G fitted as for qfilter)."
    )

    estimator: Literal["value"] = "value"
    calibration_episodes: int = Field(
        200, ge=10, description="'value': guide rollouts from perturbed states to calibrate on."
    )


@dataclass(frozen=True)
class ValueReport:
    """The value threshold's calibration, and whether it came from the cache."""

    calibration: Calibration
    episodes: int
    seconds: float
    cache: str
    cache_path: str

    def describe(self) -> str:
        c = self.calibration
        return (
            f"value estimate ({self.cache}): V^G >= {c.threshold:.2f}, where the guide "
            f"recovered {c.precision:.2f} of {self.episodes} perturbed rollouts' states; "
            f"conservatism {c.missed:.2f}"
        )

    def cached(self) -> dict[str, Any]:
        """What the cache keeps: the report without where it came from."""
        return {**asdict(self.calibration), "episodes": self.episodes, "seconds": self.seconds}

    def to_json(self) -> dict[str, Any]:
        report = {**self.cached(), "cache": self.cache, "cache_path": self.cache_path}
        return {"estimator": "value", "report": report}

    @classmethod
    def from_report(cls, r: dict[str, Any]) -> ValueReport:
        names = Calibration.__dataclass_fields__
        calibration = Calibration(**{k: v for k, v in r.items() if k in names})
        return cls(calibration, r["episodes"], r["seconds"], r["cache"], r["cache_path"])


def calibration_key(ctx: FitContext, sc: ValueSupervisorConfig) -> str:
    depends_on = {
        "guide_q": ctx.guide_value_key(),
        "precision": sc.value_precision,
        "episodes": sc.calibration_episodes,
        "perturb_steps": sc.perturb_steps,
        "version": ESTIMATE_VERSION,
        **labels_key(ctx.env_id),
    }
    return hashlib.sha256(json.dumps(depends_on, sort_keys=True).encode()).hexdigest()[:20]


def calibrate_value(ctx: FitContext, sc: ValueSupervisorConfig, guide_q: GuideValue) -> ValueReport:
    """The value threshold from guide rollouts that start with random actions: each
    rollout's state at the handover is labelled recovered when the episode ends in
    success without entering the unsafe set. Cached by Q^G's key and the settings."""
    name = f"value-{calibration_key(ctx, sc)}.json"
    path = str(ctx.cache.file(name))

    def load(stored: dict[str, Any], _: Any) -> ValueReport:
        return ValueReport.from_report({**stored, "cache": "hit", "cache_path": path})

    def fit() -> Fit[ValueReport]:
        started = time.perf_counter()
        obs, goal, labels = ctx.labelled_states(sc.calibration_episodes, sc.perturb_steps)
        action = np.asarray(ctx.guide.act(obs, goal), np.float32)
        values = np.asarray(guide_q.q(obs, goal, action), np.float64)
        try:
            calibration = calibrate_threshold(values, labels, sc.value_precision)
        except ValueError as exc:
            raise EstimateError(f"value estimate for {ctx.env_id}: {exc}") from None
        seconds = round(time.perf_counter() - started, 1)
        report = ValueReport(calibration, sc.calibration_episodes, seconds, "miss", path)
        return report, report.cached(), []

    return ctx.cache.cached(name, load, fit)


class ValueKind:
    name = "value"
    settings = ValueSupervisorConfig
    wire_fields = frozenset({"threshold", "top"})

    def load_or_fit(
        self, ctx: FitContext, settings: ValueSupervisorConfig, run_dir: Path | None
    ) -> Fitted:
        guide_q = ctx.guide_value(None if run_dir is None else run_dir / GUIDE_Q_FILE)
        record = stored_record(run_dir)
        if record is None:
            report = calibrate_value(ctx, settings, guide_q)
        else:
            report = self.read_report(record)
        estimate = ValueEstimate(guide_q, ctx.guide, report.calibration.threshold)
        keep = RunFile(GUIDE_Q_FILE, lambda path: ctx.keep_guide_value(guide_q, path))
        return Fitted(estimate, report, DEFAULT_TAKEOVER_MARGIN, (keep,))

    def describe(
        self, estimate: RoAEstimate, env_id: str, guide: Guide
    ) -> tuple[dict[str, Any], dict[str, np.ndarray]] | None:
        if not isinstance(estimate, ValueEstimate):
            return None
        from agent.guide_q import GuideQ

        if not isinstance(estimate.value, GuideQ):
            return None
        if estimate.guide != guide:
            raise ValueError(f"the estimate is of guide {estimate.guide}, not of {guide.name}")
        return {"threshold": estimate.threshold, "top": estimate.top}, estimate.value.to_arrays()

    def check_wire(
        self, fields: dict[str, Any], arrays: dict[str, np.ndarray], judge_action: bool
    ) -> dict[str, Any]:
        threshold, top = number(fields, "threshold"), number(fields, "top")
        if not threshold < top:
            raise ValueError(f"threshold {threshold} is not below top {top}")
        _check_guide_q(arrays)
        return {"threshold": threshold, "top": top}

    def rebuild(
        self, fields: dict[str, Any], arrays: dict[str, np.ndarray], env_id: str, guide: Guide
    ) -> RoAEstimate:
        # Imported here: torch is slow to import, and only the value estimate needs it.
        from agent.guide_q import GuideQ

        return ValueEstimate(GuideQ.from_arrays(arrays), guide, fields["threshold"], fields["top"])

    def prepare_worker(self) -> None:
        import torch

        # Q^G of one state per step: a thread pool only costs, and local workers share
        # the learner's cores.
        torch.set_num_threads(1)

    def read_report(self, record: dict[str, Any]) -> ValueReport:
        return ValueReport.from_report(record["report"])


VALUE = ValueKind()

_NORM_KEYS = ("sum", "sumsq", "count", "eps", "clip")
_NORMALISERS = frozenset(f"{p}_{k}" for p in ("obs", "goal") for k in _NORM_KEYS)
_COUNTS = frozenset({"obs_count", "goal_count"})


def _check_guide_q(arrays: dict[str, np.ndarray]) -> None:
    """Q^G's arrays form a twin critic and two normalisers (see ``GuideQ.to_arrays``)."""
    # Sized by w0: its inputs are the normalised observation and goal, and the action.
    inputs = check_network(
        arrays,
        "Q^G",
        heads=True,
        others=_NORMALISERS,
        inputs=None,
        integers=_COUNTS,
        what="a critic",
    )
    features = sum(_check_normaliser(arrays, p) for p in ("obs", "goal"))
    if inputs <= features:
        raise ValueError(
            f"Q^G takes {inputs} inputs: no room for an action beside {features} of "
            "observation and goal"
        )


def _check_normaliser(arrays: dict[str, np.ndarray], prefix: str) -> int:
    """The normaliser's width, once its statistics are seen to fit."""
    width = arrays[f"{prefix}_sum"].shape
    if len(width) != 1 or arrays[f"{prefix}_sumsq"].shape != width:
        raise ValueError(f"Q^G's {prefix} normaliser sums are not two vectors of one size")
    if arrays[f"{prefix}_count"].shape != () or arrays[f"{prefix}_count"] < 0:
        raise ValueError(f"Q^G's {prefix} normaliser count is not a count")
    for k in ("eps", "clip"):
        if arrays[f"{prefix}_{k}"].shape != () or not arrays[f"{prefix}_{k}"] > 0:
            raise ValueError(f"Q^G's {prefix} normaliser {k} is not a positive number")
    return int(width[0])
