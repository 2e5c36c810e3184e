"""The estimator 'classifier': ``P(guide recovers | s, g)`` from a small MLP above a chosen
threshold (``supervisor.classifier_estimate``); its settings, ``ClassifierSupervisorConfig``.

Cached in ``$SHEPHERD_CACHE/roa/classifier-KEY.{json,npz}`` under the task, the guide, the
seed and every setting; the run keeps the network in ``supervisor_classifier.npz``.
Workers receive the network as raw arrays and run it in numpy."""

from __future__ import annotations

import hashlib
import json
import time
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any, Literal

import numpy as np
from pydantic import Field, model_validator

from agent.progress import ROA_FIT
from controllers.guides import Guide, identity
from supervisor.classifier_estimate import (
    ClassifierEstimate,
    ClassifierSettings,
    LogisticMLP,
    fit_classifier,
)
from supervisor.estimate import Measured, RoAEstimate, measure
from supervisor.estimators.registry import (
    CALIBRATION_SEED_OFFSET,
    DEFAULT_TAKEOVER_MARGIN,
    ESTIMATE_VERSION,
    FitContext,
    Fitted,
    RunFile,
    labels_key,
    stored_record,
)
from supervisor.estimators.store import Fit, read_arrays, write_arrays
from supervisor.estimators.value import PerturbedRolloutsConfig
from supervisor.estimators.wire import check_network, number
from supervisor.lyapunov import EstimateError
from supervisor.value_estimate import Calibration

CLASSIFIER_FILE = "supervisor_classifier.npz"
EVALUATION_SHARE = 0.2
"""Share of the classifier's episodes held out of its fit and its threshold, for the report."""


class ClassifierSupervisorConfig(PerturbedRolloutsConfig):
    """'classifier': P(guide recovers | s, g) from a small MLP, above a chosen threshold."""

    summary = (
        "for tasks without a model, P(guide recovers | s, g) from a small MLP fitted on guide "
        "rollouts from perturbed states, above a threshold chosen as the value's."
    )

    estimator: Literal["classifier"] = "classifier"
    classifier_episodes: int = Field(
        2500,
        ge=20,
        description="'classifier': guide rollouts from perturbed states (one labelled state "
        "each): 60% to fit the network on, 20% to choose its threshold on, 20% held out for "
        "the report. More than 'value' needs: the network learns the boundary from them "
        "(bench/roa_estimators.py: its 1000-state fits fell short of 0.9 precision on "
        "FetchPickAndPlace held-out states, its 2000-state ones did not).",
    )
    classifier_hidden: tuple[int, ...] = Field(
        (64, 64),
        min_length=1,
        description="'classifier': hidden layer widths of its MLP.",
        # What _widths_positive checks, for the JSON schema (its message stays the same).
        json_schema_extra={"items": {"type": "integer", "minimum": 1}},
    )
    classifier_epochs: int = Field(
        100, ge=1, description="'classifier': passes over the fit states (Adam, batch 128)."
    )

    def cannot_judge_action(self) -> str | None:
        return (
            "the classifier estimate cannot judge actions (it predicts no step); "
            "set judge=state, or use estimator=value or model"
        )

    @classmethod
    def json_schema_rules(cls, schema: dict[str, Any]) -> None:
        super().json_schema_rules(schema)
        # cannot_judge_action: the state only.
        schema["properties"]["judge"]["anyOf"] = [{"const": "state"}, {"type": "null"}]

    @model_validator(mode="after")
    def _widths_positive(self) -> ClassifierSupervisorConfig:
        if any(w <= 0 for w in self.classifier_hidden):
            raise ValueError("classifier_hidden: every layer width must be positive")
        return self


@dataclass(frozen=True)
class ClassifierReport:
    """The classifier's fit, its threshold's calibration and its held-out measure."""

    calibration: Calibration
    fit_states: int
    threshold_states: int
    fit_loss: float
    fit_accuracy: float
    held_out: Measured
    episodes: int
    gather_seconds: float
    fit_seconds: float
    cache: str
    cache_path: str

    def describe(self) -> str:
        h = self.held_out
        return (
            f"classifier estimate ({self.cache}): P(guide recovers) >= "
            f"{self.calibration.threshold:.3f}, fitted on {self.fit_states} of {self.episodes} "
            f"perturbed rollouts' states; held out: precision {h.precision:.2f}, coverage "
            f"{h.coverage:.2f}"
        )

    def cached(self) -> dict[str, Any]:
        """What the cache keeps: the report without where it came from."""
        fields = asdict(self)
        del fields["cache"], fields["cache_path"]
        return {**fields.pop("calibration"), **fields}

    def to_json(self) -> dict[str, Any]:
        report = {**self.cached(), "cache": self.cache, "cache_path": self.cache_path}
        return {"estimator": "classifier", "report": report}

    @classmethod
    def from_report(cls, r: dict[str, Any]) -> ClassifierReport:
        names = Calibration.__dataclass_fields__
        return cls(
            calibration=Calibration(**{k: v for k, v in r.items() if k in names}),
            held_out=Measured(**r["held_out"]),
            **{k: r[k] for k in cls.__dataclass_fields__ if k not in ("calibration", "held_out")},
        )


def classifier_settings(cfg: ClassifierSupervisorConfig) -> ClassifierSettings:
    return ClassifierSettings(hidden=cfg.classifier_hidden, epochs=cfg.classifier_epochs)


def classifier_key(ctx: FitContext, sc: ClassifierSupervisorConfig) -> str:
    depends_on = {
        "task": ctx.env_id,
        **identity(ctx.guide),
        "seed": ctx.seed,
        "precision": sc.value_precision,
        "episodes": sc.classifier_episodes,
        "perturb_steps": sc.perturb_steps,
        "settings": asdict(classifier_settings(sc)),
        "version": ESTIMATE_VERSION,
        **labels_key(ctx.env_id),
    }
    return hashlib.sha256(json.dumps(depends_on, sort_keys=True).encode()).hexdigest()[:20]


def load_classifier(path: Path) -> LogisticMLP:
    return LogisticMLP.from_arrays(read_arrays(path))


def calibrate_classifier(
    ctx: FitContext, sc: ClassifierSupervisorConfig
) -> tuple[ClassifierEstimate, ClassifierReport]:
    """The classifier estimate and its report, from ``classifier_episodes`` perturbed guide
    rollouts: ``EVALUATION_SHARE`` of them held out, the rest split by ``fit_classifier``
    between the network's fit and its threshold. Cached (report and weights) by the task,
    the guide, the seed and the settings."""
    key = classifier_key(ctx, sc)
    report_name, weights_name = f"classifier-{key}.json", f"classifier-{key}.npz"
    path = str(ctx.cache.file(report_name))

    def load(
        stored: dict[str, Any], arrays: list[dict[str, np.ndarray]]
    ) -> tuple[ClassifierEstimate, ClassifierReport]:
        report = ClassifierReport.from_report({**stored, "cache": "hit", "cache_path": path})
        net = LogisticMLP.from_arrays(arrays[0])
        return ClassifierEstimate(net, report.calibration.threshold), report

    def fit() -> Fit[tuple[ClassifierEstimate, ClassifierReport]]:
        estimate, report = fit_and_measure(ctx, sc, path)
        return (estimate, report), report.cached(), [estimate.net.to_arrays()]

    return ctx.cache.cached(report_name, load, fit, arrays=[weights_name])


def fit_and_measure(
    ctx: FitContext, sc: ClassifierSupervisorConfig, cache_path: str
) -> tuple[ClassifierEstimate, ClassifierReport]:
    """Gather, fit, choose the threshold and measure on the held-out states; uncached."""
    started = time.perf_counter()
    obs, goal, labels = ctx.labelled_states(sc.classifier_episodes, sc.perturb_steps)
    gathered = time.perf_counter()
    order = np.random.default_rng([ctx.seed, CALIBRATION_SEED_OFFSET]).permutation(len(labels))
    n_eval = round(EVALUATION_SHARE * len(labels))
    held, train = order[:n_eval], order[n_eval:]
    ctx.progress(ROA_FIT, 0, 1)
    try:
        estimate, fit = fit_classifier(
            obs[train],
            goal[train],
            labels[train],
            precision=sc.value_precision,
            seed=ctx.seed,
            settings=classifier_settings(sc),
        )
    except ValueError as exc:
        raise EstimateError(f"classifier estimate for {ctx.env_id}: {exc}") from None
    ctx.progress(ROA_FIT, 1, 1)
    report = ClassifierReport(
        calibration=fit.calibration,
        fit_states=fit.fit_states,
        threshold_states=fit.threshold_states,
        fit_loss=fit.final_loss,
        fit_accuracy=fit.fit_accuracy,
        held_out=measure(estimate.margin(obs[held], goal[held]), labels[held]),
        episodes=sc.classifier_episodes,
        gather_seconds=round(gathered - started, 1),
        fit_seconds=round(time.perf_counter() - gathered, 1),
        cache="miss",
        cache_path=cache_path,
    )
    return estimate, report


class ClassifierKind:
    name = "classifier"
    settings = ClassifierSupervisorConfig
    wire_fields = frozenset({"threshold"})

    def load_or_fit(
        self, ctx: FitContext, settings: ClassifierSupervisorConfig, run_dir: Path | None
    ) -> Fitted:
        record = stored_record(run_dir)
        net_path = None if run_dir is None else run_dir / CLASSIFIER_FILE
        if record is not None and net_path is not None and net_path.exists():
            report = self.read_report(record)
            estimate = ClassifierEstimate(load_classifier(net_path), report.calibration.threshold)
        else:
            estimate, report = calibrate_classifier(ctx, settings)
        net = estimate.net
        keep = RunFile(CLASSIFIER_FILE, lambda path: write_arrays(path, net.to_arrays()))
        return Fitted(estimate, report, DEFAULT_TAKEOVER_MARGIN, (keep,))

    def describe(
        self, estimate: RoAEstimate, env_id: str, guide: Guide
    ) -> tuple[dict[str, Any], dict[str, np.ndarray]] | None:
        if not isinstance(estimate, ClassifierEstimate):
            return None
        return {"threshold": estimate.threshold}, estimate.net.to_arrays()

    def check_wire(
        self, fields: dict[str, Any], arrays: dict[str, np.ndarray], judge_action: bool
    ) -> dict[str, Any]:
        if judge_action:
            raise ValueError("a 'classifier' spec cannot judge actions")
        threshold = number(fields, "threshold")
        if not 0.0 < threshold < 1.0:
            raise ValueError(f"threshold {threshold} is not a probability in (0, 1)")
        _check_classifier(arrays)
        return {"threshold": threshold}

    def rebuild(
        self, fields: dict[str, Any], arrays: dict[str, np.ndarray], env_id: str, guide: Guide
    ) -> RoAEstimate:
        return ClassifierEstimate(LogisticMLP.from_arrays(arrays), fields["threshold"])

    def prepare_worker(self) -> None:
        pass

    def read_report(self, record: dict[str, Any]) -> ClassifierReport:
        return ClassifierReport.from_report(record["report"])


CLASSIFIER = ClassifierKind()


def _check_classifier(arrays: dict[str, np.ndarray]) -> None:
    """The network's arrays form an MLP from ``len(mean)`` inputs to one logit."""
    check_network(arrays, "the classifier", heads=False)
