"""The estimator 'classifier': ``P(guide recovers | s, g)`` from a small MLP above a chosen
threshold (``supervisor.classifier``).

Cached in ``$SHEPHERD_CACHE/roa/classifier-KEY.{json,npz}`` under the task, the guide, the
seed and every setting; the run keeps the network in ``supervisor_classifier.npz``.
Workers receive the network as raw arrays and run it in numpy."""

from __future__ import annotations

import hashlib
import json
import time
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

import numpy as np

from agent.progress import ROA_FIT
from agent.supervisor_config import ClassifierSupervisorConfig, SupervisorConfig
from controllers.guides import Guide
from supervisor.classifier import (
    ClassifierEstimate,
    ClassifierSettings,
    LogisticMLP,
    fit_classifier,
)
from supervisor.estimate import Measured, RoAEstimate, measure
from supervisor.kinds.registry import (
    CALIBRATION_SEED_OFFSET,
    DEFAULT_TAKEOVER_MARGIN,
    ESTIMATE_VERSION,
    FitContext,
    Fitted,
    RunFile,
    labels_key,
    stored_record,
)
from supervisor.kinds.store import read_arrays, write_arrays
from supervisor.kinds.wire import layer_count, number
from supervisor.lyapunov import EstimateError
from supervisor.value import Calibration

CLASSIFIER_FILE = "supervisor_classifier.npz"
EVALUATION_SHARE = 0.2
"""Share of the classifier's episodes held out of its fit and its threshold, for the report."""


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
        "guide": ctx.guide.name,
        "proficiency": asdict(ctx.guide.proficiency),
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
    stored = ctx.cache.read_json(report_name)
    if stored is not None and ctx.cache.file(weights_name).exists():
        report = ClassifierReport.from_report({**stored, "cache": "hit", "cache_path": path})
        net = load_classifier(ctx.cache.file(weights_name))
        return ClassifierEstimate(net, report.calibration.threshold), report
    started = time.perf_counter()
    obs, goal, labels = ctx.labelled_states(sc.classifier_episodes, sc.perturb_steps)
    gathered = time.perf_counter()
    order = np.random.default_rng([ctx.seed, CALIBRATION_SEED_OFFSET]).permutation(len(labels))
    n_eval = round(EVALUATION_SHARE * len(labels))
    held, train = order[:n_eval], order[n_eval:]
    ctx.progress(ROA_FIT, 0, 1)
    try:
        estimate, fit = fit_classifier(obs[train], goal[train], labels[train],
                                       precision=sc.value_precision, seed=ctx.seed,
                                       settings=classifier_settings(sc))  # fmt: skip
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
        cache_path=path,
    )
    ctx.cache.write_arrays(weights_name, estimate.net.to_arrays())
    ctx.cache.write_json(report_name, report.cached())
    return estimate, report


class ClassifierKind:
    name = "classifier"
    settings = ClassifierSupervisorConfig
    wire_fields = frozenset({"threshold"})

    def load_or_fit(
        self, ctx: FitContext, settings: SupervisorConfig, run_dir: Path | None
    ) -> Fitted:
        assert isinstance(settings, ClassifierSupervisorConfig)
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
    layers = layer_count(arrays)
    expected = {f"{k}{i}" for k in "wb" for i in range(layers)} | {"mean", "std"}
    if layers == 0 or set(arrays) != expected:
        missing, extra = sorted(expected - set(arrays)), sorted(set(arrays) - expected)
        raise ValueError(f"the classifier's arrays are not an MLP: missing {missing}, "
                         f"extra {extra}")  # fmt: skip
    for name, a in arrays.items():
        if a.dtype.kind != "f" or not np.isfinite(a).all():
            raise ValueError(f"the classifier's array '{name}' is not finite floats")
    width = arrays["mean"].shape
    if len(width) != 1 or width[0] < 1 or arrays["std"].shape != width:
        raise ValueError("the classifier's mean and std are not two vectors of one size")
    if not (arrays["std"] > 0).all():
        raise ValueError("the classifier's std is not positive")
    size = width[0]
    for i in range(layers):
        w, b = arrays[f"w{i}"], arrays[f"b{i}"]
        out = 1 if i == layers - 1 else (w.shape[1] if w.ndim == 2 else -1)
        if w.shape != (size, out) or b.shape != (out,) or out < 1:
            raise ValueError(f"the classifier's layer {i} has shapes {w.shape} and {b.shape}: "
                             "no chain")  # fmt: skip
        size = out
