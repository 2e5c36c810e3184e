"""The supervisor as plain data, for simulator workers.

The supervisor runs on the worker, next to the plant: a takeover must not wait on the
network (DESIGN.md). A worker may be on another machine and must not unpickle anything
it receives, so the learner sends a description instead: which estimate, its numbers,
the takeover rule's margins, and for the value estimate Q^G's arrays (for the classifier
estimate, its network's). The worker rebuilds
the same ``GuideSupervisor`` from it, around the task's built-in guide, undegraded: the
guide the estimate is of, as ``service.jobs`` builds it for local collection.

Everything received is validated here (``SupervisorSpec.from_wire``), before anything is
built from it; a spec that does not fit raises ``ValueError`` naming the field.
"""

from __future__ import annotations

import hashlib
import json
import math
import re
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from supervisor.classifier import ClassifierEstimate, LogisticMLP
from supervisor.estimate import LevelSetEstimate
from supervisor.predicted import PredictedLevelSet
from supervisor.takeover import GuideSupervisor, TakeoverRule
from supervisor.value import ValueEstimate

ESTIMATORS = ("model", "value", "classifier")
MAX_LOOKAHEAD = 1000
"""As ``SupervisorConfig.lookahead`` allows: the prediction is built as one casadi
expression, which a larger number would make a worker spend long building."""
_LEVEL_SET_KEYS = {"p", "level", "goal_to_state", "wrap_dims"}
_ESTIMATOR_KEYS = {
    "model": {"level_set", "lookahead"},
    "value": {"threshold", "top"},
    "classifier": {"threshold"},
}


@dataclass(frozen=True)
class SupervisorSpec:
    """What a worker needs to rebuild the learner's supervisor."""

    estimator: str
    """'model' (a Lyapunov level set), 'value' (Q^G above a threshold) or 'classifier'
    (the probability that the guide recovers, above a threshold)."""
    takeover_margin: float
    release_margin: float
    judge_action: bool = False
    """The takeover rule judges the learner's action, not the state ('model' with a
    lookahead, or 'value' by ``Q^G(s, a)``)."""
    level_set: dict[str, Any] | None = None
    """'model': the level set as ``LevelSetEstimate.to_json`` writes it."""
    lookahead: int = 0
    """'model': guide steps predicted on the task's model (``PredictedLevelSet``), which
    judges actions; 0: the level set alone, judging states."""
    threshold: float | None = None
    """'value': the calibrated threshold on ``V^G``; 'classifier': ``p0``, in (0, 1)."""
    top: float | None = None
    """'value': the largest value the task's returns allow."""
    guide_q: dict[str, np.ndarray] = field(default_factory=dict)
    """'value': Q^G as ``GuideQ.to_arrays`` writes it; these travel as raw arrays."""
    classifier: dict[str, np.ndarray] = field(default_factory=dict)
    """'classifier': the network as ``LogisticMLP.to_arrays`` writes it, as raw arrays."""

    @property
    def arrays(self) -> dict[str, np.ndarray]:
        """What travels beside the header: the one estimator's arrays (none for 'model')."""
        return self.classifier if self.estimator == "classifier" else self.guide_q

    def header(self) -> dict[str, Any]:
        """The JSON part (a few numbers, and the level set's small matrices)."""
        out: dict[str, Any] = {
            "estimator": self.estimator,
            "takeover_margin": self.takeover_margin,
            "release_margin": self.release_margin,
            "judge_action": self.judge_action,
        }
        if self.estimator == "model":
            out.update(level_set=self.level_set, lookahead=self.lookahead)
        elif self.estimator == "classifier":
            out["threshold"] = self.threshold
        else:
            out.update(threshold=self.threshold, top=self.top)
        return out

    def digest(self) -> str:
        """A content hash, by which workers cache what they built from a spec."""
        h = hashlib.sha256(json.dumps(self.header(), sort_keys=True).encode())
        for name, array in sorted(self.arrays.items()):
            a = np.asarray(array)
            h.update(f"{name}:{a.dtype.str}:{a.shape}".encode())
            h.update(a.tobytes())
        return h.hexdigest()[:32]

    @classmethod
    def from_wire(cls, header: Any, arrays: dict[str, np.ndarray]) -> SupervisorSpec:
        """The spec in a received header and its arrays; ValueError names what is wrong."""
        if not isinstance(header, dict):
            raise ValueError("the supervisor spec is not an object")
        estimator = header.get("estimator")
        if estimator not in ESTIMATORS:
            raise ValueError(f"estimator {estimator!r} is not one of {', '.join(ESTIMATORS)}")
        expected = {"estimator", "takeover_margin", "release_margin", "judge_action"}
        expected |= _ESTIMATOR_KEYS[estimator]
        if set(header) != expected:
            raise ValueError(f"fields {sorted(header)} are not those of a {estimator!r} spec")
        takeover = _number(header, "takeover_margin")
        release = _number(header, "release_margin")
        TakeoverRule(takeover, release)  # raises ValueError on margins out of order
        judge_action = header["judge_action"]
        if not isinstance(judge_action, bool):
            raise ValueError(f"judge_action {judge_action!r} is not true or false")
        if judge_action and estimator == "classifier":
            raise ValueError("a 'classifier' spec cannot judge actions")
        if estimator == "model":
            if arrays:
                raise ValueError("a 'model' spec carries no arrays")
            level_set = _check_level_set(header["level_set"])
            lookahead = _check_lookahead(header["lookahead"], judge_action)
            return cls("model", takeover, release, judge_action, level_set, lookahead)
        if estimator == "classifier":
            threshold = _number(header, "threshold")
            if not 0.0 < threshold < 1.0:
                raise ValueError(f"threshold {threshold} is not a probability in (0, 1)")
            _check_classifier(arrays)
            return cls("classifier", takeover, release, threshold=threshold, classifier=arrays)
        threshold, top = _number(header, "threshold"), _number(header, "top")
        if not threshold < top:
            raise ValueError(f"threshold {threshold} is not below top {top}")
        _check_guide_q(arrays)
        return cls("value", takeover, release, judge_action, threshold=threshold, top=top,
                   guide_q=arrays)  # fmt: skip


def _check_lookahead(lookahead: Any, judge_action: bool) -> int:
    if not isinstance(lookahead, int) or isinstance(lookahead, bool):
        raise ValueError(f"lookahead {lookahead!r} is not a whole number of steps")
    if not 0 <= lookahead <= MAX_LOOKAHEAD:
        raise ValueError(f"lookahead {lookahead} is not in 0..{MAX_LOOKAHEAD}")
    if judge_action and lookahead == 0:
        raise ValueError("a 'model' spec with lookahead 0 cannot judge actions")
    return lookahead


def _finite(value: Any) -> bool:
    """A JSON number that is a finite float (JSON allows integers no float can hold)."""
    if isinstance(value, bool) or not isinstance(value, int | float):
        return False
    try:
        return math.isfinite(value)
    except OverflowError:
        return False


def _number(data: dict[str, Any], name: str) -> float:
    value = data.get(name)
    if value is None or not _finite(value):
        raise ValueError(f"{name} is not a finite number: {value!r}")
    return float(value)


def _matrix(value: Any, name: str, columns: int | None = None) -> np.ndarray:
    """A rectangular list of lists of finite numbers (strictly: no strings, no booleans)."""
    rows = value if isinstance(value, list) else None
    if rows is None or not all(isinstance(r, list) for r in rows):
        raise ValueError(f"level_set.{name} is not a list of rows")
    width = len(rows[0]) if rows else columns
    if any(len(r) != width for r in rows) or not all(_finite(x) for r in rows for x in r):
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
    level = _number(data, "level")
    if not level > 0:
        raise ValueError(f"level_set.level {level} is not positive")
    dims = data["wrap_dims"]
    if not isinstance(dims, list) or not all(
        isinstance(d, int) and not isinstance(d, bool) and 0 <= d < n for d in dims
    ):
        raise ValueError(f"level_set.wrap_dims {dims!r} is not a list of state dimensions")
    return data


_NORM_KEYS = ("sum", "sumsq", "count", "eps", "clip")


def _check_guide_q(arrays: dict[str, np.ndarray]) -> None:
    """Q^G's arrays form a twin critic and two normalisers (see ``GuideQ.to_arrays``)."""
    layers = sum(1 for k in arrays if re.fullmatch(r"w\d+", k))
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


def _check_classifier(arrays: dict[str, np.ndarray]) -> None:
    """The network's arrays form an MLP from ``len(mean)`` inputs to one logit."""
    layers = sum(1 for k in arrays if re.fullmatch(r"w\d+", k))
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


def spec_of(supervisor: GuideSupervisor, env_id: str) -> SupervisorSpec:
    """The spec of the learner's supervisor. Workers rebuild it around the task's built-in
    guide, so a supervisor with any other guide cannot be described, and is refused."""
    from agent.guide_q import GuideQ
    from controllers.guides import resolve_guide

    rule, estimate = supervisor.rule, supervisor.estimate
    guide = resolve_guide(env_id)
    if supervisor.guide != guide:
        raise ValueError(f"workers supervise with the built-in guide of {env_id} only")
    if isinstance(estimate, LevelSetEstimate):
        return SupervisorSpec(
            "model", rule.takeover_margin, rule.release_margin, level_set=estimate.to_json()
        )
    if isinstance(estimate, PredictedLevelSet):
        return SupervisorSpec(
            "model", rule.takeover_margin, rule.release_margin, rule.judge_action,
            level_set=estimate.level_set.to_json(), lookahead=estimate.horizon,
        )  # fmt: skip
    if isinstance(estimate, ValueEstimate) and isinstance(estimate.value, GuideQ):
        if estimate.guide != guide:
            raise ValueError(f"workers estimate with the built-in guide of {env_id} only")
        return SupervisorSpec(
            "value", rule.takeover_margin, rule.release_margin, rule.judge_action,
            threshold=estimate.threshold, top=estimate.top, guide_q=estimate.value.to_arrays(),
        )  # fmt: skip
    if isinstance(estimate, ClassifierEstimate):
        return SupervisorSpec(
            "classifier", rule.takeover_margin, rule.release_margin,
            threshold=estimate.threshold, classifier=estimate.net.to_arrays(),
        )  # fmt: skip
    raise TypeError(f"an estimate of type {type(estimate).__name__} cannot be sent to workers")


def build_supervisor(spec: SupervisorSpec, env_id: str) -> GuideSupervisor:
    """The ``GuideSupervisor`` a spec describes, for task ``env_id``."""
    from controllers.guides import resolve_guide

    guide = resolve_guide(env_id)
    predicted = spec.estimator == "model" and spec.lookahead > 0
    rule = TakeoverRule(spec.takeover_margin, spec.release_margin, spec.judge_action)
    if spec.estimator == "model":
        assert spec.level_set is not None
        level_set = LevelSetEstimate.from_json(spec.level_set)
        if not predicted:
            return GuideSupervisor(level_set, guide, rule)
        from supervisor.models import model_problem

        predictor = PredictedLevelSet.of(model_problem(env_id), level_set, spec.lookahead)
        return GuideSupervisor(predictor, guide, rule)
    if spec.estimator == "classifier":
        assert spec.threshold is not None
        net = LogisticMLP.from_arrays(spec.classifier)
        return GuideSupervisor(ClassifierEstimate(net, spec.threshold), guide, rule)
    # Imported here: torch is slow to import, and only the value estimate needs it.
    from agent.guide_q import GuideQ

    assert spec.threshold is not None and spec.top is not None
    estimate = ValueEstimate(GuideQ.from_arrays(spec.guide_q), guide, spec.threshold, spec.top)
    return GuideSupervisor(estimate, guide, rule)
