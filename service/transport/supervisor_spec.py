"""The supervisor as plain data, for simulator workers.

The supervisor runs on the worker, next to the plant: a takeover must not wait on the
network (DESIGN.md). A worker may be on another machine and must not unpickle anything
it receives, so the learner sends a description instead: which estimate, the takeover
rule's margins, and the estimate's own fields and raw arrays, as its estimator describes
it (``supervisor.estimators``: a level set's numbers, Q^G's arrays, the classifier network's).
The worker rebuilds the same ``GuideSupervisor`` from it, around the run's fallback
guide: the guide the estimate is of, which the spec names by its import path (None: the
task's built-in guide) and proficiency, and which the worker imports as it imports a task
module; a guide with no import path (a lambda, a closure) is refused when the spec is made
(``controllers.guides.import_path``).

Everything received is validated here (``SupervisorSpec.from_wire``, and the estimator's
``check_wire``), before anything is built from it; a spec that does not fit raises
``ValueError`` naming the field.
"""

from __future__ import annotations

import hashlib
import json
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from controllers.guides import Guide, Proficiency, import_path, resolve_guide
from supervisor.estimators import ESTIMATORS, estimator_kind
from supervisor.estimators.registry import SHARED_WIRE_FIELDS
from supervisor.estimators.wire import number
from supervisor.takeover import GuideSupervisor, TakeoverRule


@dataclass(frozen=True)
class SupervisorSpec:
    """What a worker needs to rebuild the learner's supervisor."""

    estimator: str
    """A registered estimator's name (``supervisor.estimators``)."""
    takeover_margin: float
    release_margin: float
    judge_action: bool = False
    """The takeover rule judges the learner's action, not the state."""
    guide: str | None = None
    """The fallback guide's import path (``package.module:name``); None: the task's
    built-in guide."""
    proficiency: tuple[float, float, float] = (1.0, 0.0, 0.0)
    """The fallback guide's ``Proficiency``: gain scale, noise std, random probability."""
    fields: dict[str, Any] = field(default_factory=dict)
    """The estimate's own header fields ('model': ``level_set`` and ``lookahead``;
    'value': ``threshold`` and ``top``; 'classifier': ``threshold``)."""
    arrays: dict[str, np.ndarray] = field(default_factory=dict)
    """What travels beside the header as raw arrays ('value': Q^G's, 'classifier': the
    network's, 'model': none)."""

    def header(self) -> dict[str, Any]:
        """The JSON part (a few numbers, and the level set's small matrices)."""
        return {
            "estimator": self.estimator,
            "takeover_margin": self.takeover_margin,
            "release_margin": self.release_margin,
            "judge_action": self.judge_action,
            "guide": self.guide,
            "guide_proficiency": list(self.proficiency),
            **self.fields,
        }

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
        if not isinstance(estimator, str) or estimator not in ESTIMATORS:
            raise ValueError(f"estimator {estimator!r} is not one of {', '.join(ESTIMATORS)}")
        kind = ESTIMATORS[estimator]
        if set(header) != SHARED_WIRE_FIELDS | kind.wire_fields:
            raise ValueError(f"fields {sorted(header)} are not those of a {estimator!r} spec")
        takeover = number(header, "takeover_margin")
        release = number(header, "release_margin")
        TakeoverRule(takeover, release)  # raises ValueError on margins out of order
        judge_action = header["judge_action"]
        if not isinstance(judge_action, bool):
            raise ValueError(f"judge_action {judge_action!r} is not true or false")
        guide = header["guide"]
        if guide is not None and (not isinstance(guide, str) or ":" not in guide):
            raise ValueError(f"guide {guide!r} is not an import path package.module:name")
        proficiency = _proficiency(header["guide_proficiency"])
        own = {k: header[k] for k in sorted(kind.wire_fields)}
        checked = kind.check_wire(own, arrays, judge_action)
        return cls(estimator, takeover, release, judge_action, guide, proficiency, checked, arrays)


def _proficiency(value: Any) -> tuple[float, float, float]:
    if not (isinstance(value, list) and len(value) == 3):
        raise ValueError(f"guide_proficiency {value!r} is not three numbers")
    numbers = tuple(number({"x": v}, "x") for v in value)
    Proficiency(*numbers)  # raises GuideError (a ValueError) out of range
    return numbers  # type: ignore[return-value]


def spec_of(supervisor: GuideSupervisor, env_id: str) -> SupervisorSpec:
    """The spec of the learner's supervisor, its fallback guide named by import path;
    GuideError where the guide has none (workers could not import it)."""
    rule, estimate, guide = supervisor.rule, supervisor.estimate, supervisor.guide
    if not isinstance(guide, Guide):
        raise TypeError(f"a supervisor with guide {guide!r} cannot be sent to workers")
    path = import_path(guide, env_id)
    p = guide.proficiency
    for kind in ESTIMATORS.values():
        described = kind.describe(estimate, env_id, guide)
        if described is not None:
            fields, arrays = described
            return SupervisorSpec(
                kind.name,
                rule.takeover_margin,
                rule.release_margin,
                rule.judge_action,
                path,
                (p.gain_scale, p.noise_std, p.random_prob),
                fields,
                arrays,
            )
    raise TypeError(f"an estimate of type {type(estimate).__name__} cannot be sent to workers")


def build_supervisor(spec: SupervisorSpec, env_id: str) -> GuideSupervisor:
    """The ``GuideSupervisor`` a spec describes, for task ``env_id``: its fallback guide
    imported by its path (or the task's built-in one)."""
    guide = resolve_guide(env_id, spec.guide, Proficiency(*spec.proficiency))
    estimate = estimator_kind(spec.estimator).rebuild(spec.fields, spec.arrays, env_id, guide)
    rule = TakeoverRule(spec.takeover_margin, spec.release_margin, spec.judge_action)
    return GuideSupervisor(estimate, guide, rule)
