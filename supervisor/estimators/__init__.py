"""The RoA estimators, by name (``registry``), each with its settings; importing this package
registers the built-in ones, and their settings as the ``supervisor`` sections a config may
name (``agent.supervisor_config``)."""

from supervisor.estimators.classifier import CLASSIFIER
from supervisor.estimators.model import MODEL
from supervisor.estimators.registry import (
    ESTIMATORS,
    EstimatorKind,
    FitContext,
    Fitted,
    RoAReport,
    estimator_kind,
    precheck,
    register_estimator,
    roa_report,
    unregister_estimator,
)
from supervisor.estimators.risk import RISK
from supervisor.estimators.simulator import SIMULATOR
from supervisor.estimators.value import VALUE

# One call each: every entry's settings are of its own class (``EstimatorKind[S]``).
register_estimator(MODEL)
register_estimator(VALUE)
register_estimator(CLASSIFIER)
register_estimator(RISK)
register_estimator(SIMULATOR)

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
    "unregister_estimator",
]
