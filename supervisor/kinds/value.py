"""The estimator 'value': the guide's value ``V^G = Q^G(s, a_G)`` above a threshold
calibrated on perturbed guide rollouts (``supervisor.value``).

Q^G is the job's (fitted as for qfilter, with its cache); the run keeps it in
``supervisor_guide_q.pt``. The calibration is cached in ``$SHEPHERD_CACHE/roa/value-KEY.json``
under Q^G's key and the settings. Workers receive Q^G as raw arrays."""

from __future__ import annotations

import hashlib
import json
import time
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

import numpy as np

from agent.supervisor_config import SupervisorConfig, ValueSupervisorConfig
from controllers.guides import Guide
from supervisor.estimate import RoAEstimate
from supervisor.kinds.registry import (
    DEFAULT_TAKEOVER_MARGIN,
    ESTIMATE_VERSION,
    FitContext,
    Fitted,
    RunFile,
    labels_key,
    stored_record,
)
from supervisor.kinds.wire import layer_count, number
from supervisor.lyapunov import EstimateError
from supervisor.value import Calibration, GuideValue, ValueEstimate, calibrate_threshold

GUIDE_Q_FILE = "supervisor_guide_q.pt"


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
    stored = ctx.cache.read_json(name)
    if stored is not None:
        return ValueReport.from_report({**stored, "cache": "hit", "cache_path": path})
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
    ctx.cache.write_json(name, report.cached())
    return report


class ValueKind:
    name = "value"
    settings = ValueSupervisorConfig
    wire_fields = frozenset({"threshold", "top"})

    def load_or_fit(
        self, ctx: FitContext, settings: SupervisorConfig, run_dir: Path | None
    ) -> Fitted:
        assert isinstance(settings, ValueSupervisorConfig)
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
            raise ValueError(f"workers estimate with the built-in guide of {env_id} only")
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


def _check_guide_q(arrays: dict[str, np.ndarray]) -> None:
    """Q^G's arrays form a twin critic and two normalisers (see ``GuideQ.to_arrays``)."""
    layers = layer_count(arrays)
    expected = {f"{k}{i}" for k in "wb" for i in range(layers)}
    expected |= {f"{p}_{k}" for p in ("obs", "goal") for k in _NORM_KEYS}
    if layers == 0 or set(arrays) != expected:
        missing, extra = sorted(expected - set(arrays)), sorted(set(arrays) - expected)
        raise ValueError(f"Q^G's arrays are not a critic: missing {missing}, extra {extra}")
    for name, a in arrays.items():
        kind = "integers" if name.endswith("_count") else "floats"
        if a.dtype.kind != kind[0] or not np.isfinite(a).all():
            raise ValueError(f"Q^G's array '{name}' is not finite {kind}")
    inputs = _check_critic(arrays, layers)
    features = sum(_check_normaliser(arrays, p) for p in ("obs", "goal"))
    if inputs <= features:
        raise ValueError(f"Q^G takes {inputs} inputs: no room for an action beside "
                         f"{features} of observation and goal")  # fmt: skip


def _check_critic(arrays: dict[str, np.ndarray], layers: int) -> int:
    """The critic's input size, once its layers are seen to chain to one output."""
    w0 = arrays["w0"]
    if w0.ndim != 3 or min(w0.shape) < 1:
        raise ValueError(f"Q^G's w0 has shape {w0.shape}, not [heads, in, out]")
    heads, size = w0.shape[0], w0.shape[1]
    for i in range(layers):
        w, b = arrays[f"w{i}"], arrays[f"b{i}"]
        out = 1 if i == layers - 1 else (w.shape[2] if w.ndim == 3 else -1)
        if w.shape != (heads, size, out) or b.shape != (heads, 1, out) or out < 1:
            raise ValueError(f"Q^G's layer {i} has shapes {w.shape} and {b.shape}: no chain")
        size = out
    return int(w0.shape[1])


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
