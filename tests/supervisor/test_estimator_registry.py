"""The estimator registry and its typed reports, on hand-built records."""

from __future__ import annotations

import re
from typing import Literal

import numpy as np
import pytest

from agent.supervisor_config import SupervisorConfig
from supervisor.estimators import ESTIMATORS, register_estimator, roa_report
from supervisor.estimators.classifier import ClassifierReport
from supervisor.estimators.model_report import ModelReport
from supervisor.estimators.value import ValueReport

CALIBRATION = {
    "threshold": -7.5,
    "precision": 0.92,
    "inside": 0.3,
    "recovered": 0.5,
    "missed": 0.41,
}
LEVEL_SET = {
    "level": 13.6,
    "level_decrease": 13.61,
    "level_safe": 22.4,
    "starts_feasible": 24,
    "shrinks": 0,
    "escaped_before_shrinking": 0,
    "check_samples": 200,
    "holds_in_simulation": 1.0,
    "conservatism": 0.93,
    "recovered_in_box": 0.168,
    "inside_in_box": 0.012,
    "spectral_radius": 0.98,
    "takeover_margin": 0.558,
    "seconds": 12.5,
    "settings": {"starts": 24},
    "cache": "hit",
    "cache_path": "/c/k.json",
}
LOOKAHEAD = {
    "lookahead": 100,
    "samples": 600,
    "recovered_in_box": 0.2,
    "inside_in_box": 0.195,
    "conservatism": 0.01,
    "precision": 0.93,
    "precision_converging": 1.0,
    "level_set_inside_in_box": 0.01,
    "level_set_conservatism": 0.95,
    "cache": "miss",
}
RECORDS = {
    "model": {
        "estimator": "model",
        "estimate": {"p": [[1.0]], "level": 13.6, "goal_to_state": [[1.0]], "wrap_dims": []},
        "report": LEVEL_SET,
        "lookahead": LOOKAHEAD,
    },
    "value": {
        "estimator": "value",
        "report": {
            **CALIBRATION,
            "episodes": 200,
            "seconds": 3.5,
            "cache": "miss",
            "cache_path": "/c/value-k.json",
        },
    },
    "classifier": {
        "estimator": "classifier",
        "report": {
            **CALIBRATION,
            "fit_states": 1500,
            "threshold_states": 500,
            "fit_loss": 0.5,
            "fit_accuracy": 0.7,
            "held_out": {
                "states": 500,
                "inside": 0.4,
                "precision": 0.88,
                "coverage": 0.61,
                "recovered": 0.5,
            },
            "episodes": 2500,
            "gather_seconds": 100.0,
            "fit_seconds": 2.0,
            "cache": "hit",
            "cache_path": "/c/classifier-k.json",
        },
    },
}


@pytest.mark.parametrize("name", RECORDS)
def test_a_records_typed_report_writes_the_same_record(name):
    report = roa_report(RECORDS[name])
    assert (
        type(report)
        is {"model": ModelReport, "value": ValueReport, "classifier": ClassifierReport}[name]
    )
    assert report.to_json() == RECORDS[name]


def test_reports_describe_what_shepherd_train_prints():
    model = roa_report(RECORDS["model"]).describe().splitlines()
    assert model == [
        "RoA estimate (hit): level 13.6 (decrease 13.6, safe box 22.4, 0 shrink(s) after "
        "simulation), holds for 1.00 of 200 sampled states; conservatism 0.93; certified "
        "takeover margin 0.558",
        "looked ahead 100 guide steps on the model (miss): holds 0.195 of the box against "
        "the level set's 0.010; conservatism 0.01 (level set 0.95), precision 1.00; the "
        "learner's actions are judged by the state they lead to",
    ]
    assert roa_report(RECORDS["value"]).describe() == (
        "value estimate (miss): V^G >= -7.50, where the guide recovered 0.92 of 200 "
        "perturbed rollouts' states; conservatism 0.41"
    )
    assert roa_report(RECORDS["classifier"]).describe() == (
        "classifier estimate (hit): P(guide recovers) >= -7.500, fitted on 1500 of 2500 "
        "perturbed rollouts' states; held out: precision 0.88, coverage 0.61"
    )


def test_an_estimator_is_registered_once_with_settings_of_its_own_name():
    class Settings(SupervisorConfig):
        estimator: Literal["other"] = "other"

    class Misnamed:
        name = "mine"
        settings = Settings

    with pytest.raises(ValueError, match="the settings of estimator 'mine' name another"):
        register_estimator(Misnamed())  # type: ignore[arg-type]

    class Again:
        name = "model"
        settings = ESTIMATORS["model"].settings

    with pytest.raises(ValueError, match="estimator 'model' is registered already"):
        register_estimator(Again())  # type: ignore[arg-type]
    assert list(ESTIMATORS) == ["model", "value", "classifier", "risk", "simulator"]


def numbers_in(text: str) -> list[float]:
    return [float(n) for n in re.findall(r"-?\d+\.\d+(?:e-?\d+)?", text)]


def test_cache_keys_are_those_the_estimates_were_cached_under_before(monkeypatch):
    """Computed by the code before the registry: estimates cached then are found now, for
    a task whose unsafe predicates are as they were (none named); naming predicates changes
    the labels of the calibration rollouts, and so the value and classifier keys."""
    from supervisor.estimators import registry

    named = registry.unsafe_predicates("FetchReach-v4")
    assert named  # FetchReach's gripper predicates: its labels are not those of before
    monkeypatch.setattr(registry, "unsafe_predicates", lambda env_id: {})
    from controllers.guides import resolve_guide
    from service.runs.roa_store import JobFitContext
    from supervisor.estimators.classifier import classifier_key
    from supervisor.estimators.model import cache_key, lyapunov_settings
    from supervisor.estimators.value import calibration_key
    from supervisor.models import model_problem
    from tests.conftest import tiny_config

    model = tiny_config(task="CartPoleGoal-v0").supervisor
    assert isinstance(model, ESTIMATORS["model"].settings)
    # The fingerprint as it was where those estimates were cached. Its LQR gain's last
    # digits depend on the CPU (scipy's Riccati solution differs by up to 2e-12 between
    # an Intel Xeon and an AMD EPYC), so the live one must agree with it to 1e-9, and the
    # key is pinned for the stored text.
    fingerprint = (
        "(CartPoleParams(cart_mass=1.0, pole_mass=0.1, pole_com=0.5, force_limit=5.0, "
        "gravity=9.81, timestep=0.005, frame_skip=4, rail_limit=1.0, unsafe_angle=0.5, "
        "unsafe_position=0.95, goal_range=0.3, position_tolerance=0.05, angle_tolerance=0.2), "
        "[[-0.286836419625, -6.292701816539, -0.500006452568, -1.603919639847]], "
        "[0.01, 1.0, 1.0, 1.0])"
    )
    live = model_problem("CartPoleGoal-v0").fingerprint
    assert live.split("[[")[0] == fingerprint.split("[[")[0]
    assert np.allclose(
        numbers_in(live.split("[[")[1]), numbers_in(fingerprint.split("[[")[1]), rtol=0, atol=1e-9
    )
    assert cache_key("CartPoleGoal-v0", fingerprint, lyapunov_settings(model)) == (
        "c16c18defc24a2981019"
    )
    guide = resolve_guide("FetchReach-v4")
    value = tiny_config(**{"supervisor.estimator": "value", "supervisor.calibration_episodes": 20})
    ctx = JobFitContext(value, None, None, guide)  # type: ignore[arg-type]
    assert calibration_key(ctx, value.supervisor) == "f804d7c39c483277aa33"  # type: ignore[arg-type]
    classifier = tiny_config(
        **{
            "supervisor.estimator": "classifier",
            "supervisor.classifier_episodes": 40,
            "supervisor.classifier_hidden": [16],
        }
    )
    ctx = JobFitContext(classifier, None, None, guide)  # type: ignore[arg-type]
    assert classifier_key(ctx, classifier.supervisor) == "479e208f1ec3de645183"  # type: ignore[arg-type]
    monkeypatch.setattr(registry, "unsafe_predicates", lambda env_id: named)
    assert classifier_key(ctx, classifier.supervisor) != "479e208f1ec3de645183"  # type: ignore[arg-type]
    ctx = JobFitContext(value, None, None, guide)  # type: ignore[arg-type]
    assert calibration_key(ctx, value.supervisor) != "f804d7c39c483277aa33"  # type: ignore[arg-type]
