"""The ``supervisor`` section: the settings of the estimator it names, and what the flat
section of earlier versions (every estimator's settings in one class) still means."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from agent.config import ConfigError, TrainConfig
from agent.run_dir import RunDirectory
from service.runs.compose import ResumeMismatchError, resolve_resume
from supervisor.estimators.classifier import ClassifierSupervisorConfig
from supervisor.estimators.model import ModelSupervisorConfig
from supervisor.estimators.value import ValueSupervisorConfig

FLAT = {
    "enabled": True,
    "estimator": "model",
    "takeover_margin": None,
    "release_margin": 0.8,
    "judge": None,
    "lookahead": 100,
    "in_evaluation": True,
    "starts": 24,
    "check_samples": 200,
    "conservatism_samples": 600,
    "value_precision": 0.9,
    "calibration_episodes": 200,
    "perturb_steps": 20,
    "classifier_episodes": 2500,
    "classifier_hidden": [64, 64],
    "classifier_epochs": 100,
}
"""A supervisor section as config.json held it before: every field of every estimator."""


def test_each_estimator_has_its_own_settings():
    assert isinstance(TrainConfig().supervisor, ModelSupervisorConfig)
    value = TrainConfig.build({"supervisor": {"estimator": "value"}}).supervisor
    assert isinstance(value, ValueSupervisorConfig) and value.calibration_episodes == 200
    dumped = TrainConfig().model_dump()["supervisor"]
    assert dumped["lookahead"] == 100 and "calibration_episodes" not in dumped
    classifier = TrainConfig.build({"supervisor": {"estimator": "classifier"}})
    assert isinstance(classifier.supervisor, ClassifierSupervisorConfig)
    assert TrainConfig.build(classifier.model_dump(mode="json")) == classifier


def test_a_stored_flat_section_loads_with_the_same_meaning(tmp_path: Path):
    flat = {**FLAT, "starts": 4}
    stored = TrainConfig.build({"task": "CartPoleGoal-v0", "supervisor": flat})
    sc = stored.supervisor
    assert isinstance(sc, ModelSupervisorConfig)
    assert (sc.enabled, sc.starts, sc.lookahead, sc.judges_action) == (True, 4, 100, True)
    for name in ("value", "classifier"):
        other = TrainConfig.build({"supervisor": {**FLAT, "estimator": name}}).supervisor
        assert other.estimator == name and other.model_dump()["value_precision"] == 0.9
    # A run directory written before resumes, its flat section read as the model's.
    run = RunDirectory.create(tmp_path / "run", stored)
    document = json.loads(run.config_path.read_text())
    document["config"]["supervisor"] = flat
    run.config_path.write_text(json.dumps(document))
    loaded = RunDirectory.open(tmp_path / "run").load_config()
    assert loaded == stored
    assert resolve_resume(loaded, {"steps": 20_000}).steps == 20_000


def test_another_estimators_setting_off_its_default_is_refused_named():
    with pytest.raises(
        ConfigError,
        match=r"supervisor\.calibration_episodes: a setting of "
        "estimator 'value', not of 'model'",
    ):
        TrainConfig.build({"supervisor": {**FLAT, "calibration_episodes": 20}})
    with pytest.raises(
        ConfigError,
        match=r"supervisor\.lookahead: a setting of estimator "
        "'model', not of 'classifier'",
    ):
        TrainConfig.build({"supervisor": {**FLAT, "estimator": "classifier", "lookahead": 5}})


@pytest.mark.parametrize(
    ("data", "field"),
    [
        ({"estimator": "lyapunov"}, "supervisor.estimator: 'lyapunov' is not one of"),
        ({"estimator": "value", "calibration_episodes": 3}, "supervisor.calibration_episodes"),
        ({"estimator": "classifier", "classifier_hidden": [0]}, "classifier_hidden"),
        ({"nope": 1}, "supervisor.nope: unknown setting"),
        ({"release_margin": "high"}, "supervisor.release_margin"),
    ],
)
def test_a_bad_supervisor_setting_names_its_field(data, field):
    with pytest.raises(ConfigError, match=field.replace(".", r"\.")):
        TrainConfig.build({"supervisor": data})


@pytest.mark.parametrize(
    "overrides",
    [
        {"supervisor.estimator": "value", "supervisor.calibration_episodes": 20},
        {"supervisor.calibration_episodes": 20, "supervisor.estimator": "value"},
    ],
)
def test_switching_the_estimator_by_dotted_keys_brings_its_settings(overrides):
    base = TrainConfig().with_overrides({"supervisor.release_margin": 0.7})
    sc = base.with_overrides(overrides).supervisor
    assert isinstance(sc, ValueSupervisorConfig)
    assert (sc.calibration_episodes, sc.perturb_steps, sc.release_margin) == (20, 20, 0.7)
    with pytest.raises(ConfigError, match="unknown setting 'supervisor.calibration_episodes'"):
        base.with_overrides({"supervisor.calibration_episodes": 20})


def test_a_resume_that_switches_the_estimator_is_refused_naming_it():
    stored = TrainConfig.build({"supervisor": {"enabled": True}})
    with pytest.raises(ResumeMismatchError, match="supervisor.estimator='value'"):
        resolve_resume(stored, {"supervisor.estimator": "value"})


@pytest.mark.parametrize(
    ("task", "estimator"),
    [
        ("FetchPush-v4", "risk"),
        ("FetchPickAndPlace-v4", "risk"),
        ("FetchSlide-v4", "risk"),
        ("FetchReach-v4", "risk"),  # no entry of its own and no model
        ("CartPoleGoal-v0", "model"),
    ],
)
def test_a_supervised_run_naming_no_estimator_uses_its_tasks(task, estimator):
    built = TrainConfig.build({"task": task, "supervisor": {"enabled": True}})
    strict = TrainConfig.model_validate_json(
        json.dumps({"task": task, "supervisor": {"enabled": True}}), strict=True
    )
    flagged = TrainConfig.build({"task": task}).with_overrides({"supervisor.enabled": True})
    assert built.supervisor.estimator == strict.supervisor.estimator == estimator
    assert flagged.supervisor.estimator == estimator
    # Chosen once: the stored config names it, and loads with the same estimator.
    assert TrainConfig.build(json.loads(built.model_dump_json())) == built


def test_the_task_default_brings_its_settings_and_a_named_estimator_wins():
    unsupervised = TrainConfig.build({"task": "FetchPush-v4"})
    assert unsupervised.supervisor.estimator == "model"  # unsupervised: nothing chosen
    risk = unsupervised.with_overrides({"supervisor.enabled": True, "supervisor.risk_gamma": 0.8})
    assert risk.supervisor.estimator == "risk" and risk.supervisor.risk_gamma == 0.8
    named = {"supervisor.enabled": True, "supervisor.estimator": "classifier"}
    assert unsupervised.with_overrides(named).supervisor.estimator == "classifier"
    spec = {"task": "FetchPush-v4", "supervisor": {"enabled": True, "estimator": "value"}}
    assert TrainConfig.build(spec).supervisor.estimator == "value"
    # Once chosen it stays, even with the supervisor switched off and on again.
    off = risk.with_overrides({"supervisor.enabled": False})
    assert off.with_overrides({"supervisor.enabled": True}).supervisor.estimator == "risk"
