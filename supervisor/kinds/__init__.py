"""The RoA estimators, by name (``registry``); the built-in ones register here."""

from supervisor.kinds.classifier import CLASSIFIER
from supervisor.kinds.model import MODEL
from supervisor.kinds.registry import (
    ESTIMATORS,
    EstimatorKind,
    FitContext,
    Fitted,
    RoAReport,
    estimator_kind,
    precheck,
    register_estimator,
    roa_report,
)
from supervisor.kinds.risk import RISK
from supervisor.kinds.simulator import SIMULATOR
from supervisor.kinds.value import VALUE

for _kind in (MODEL, VALUE, CLASSIFIER, RISK, SIMULATOR):
    register_estimator(_kind)

__all__ = [
    "ESTIMATORS",
    "EstimatorKind",
    "FitContext",
    "Fitted",
    "RoAReport",
    "estimator_kind",
    "precheck",
    "register_estimator",
    "roa_report",
]
