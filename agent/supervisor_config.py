"""The ``supervisor`` section of a run's config: the settings every RoA estimator shares,
and the registry of each estimator's own, a subclass registered by its name.

``TrainConfig.supervisor`` is the subclass its ``estimator`` names (``SupervisorSection``
in ``agent.supervisor_section``): validated as that class and dumped with its fields. This
module names no estimator: each one's settings live beside it, in the layer above
(``supervisor/estimators/``), and ``supervisor.estimators.register_estimator`` registers
them here. Importing ``supervisor.estimators`` registers the built-in ones; the code that
builds configs does (the ``shepherd`` CLI, ``service.runs.compose``, the tests'
``conftest.py``), and until a process has, no config can be built (``settings_of`` says so).
"""

from __future__ import annotations

from typing import Any, ClassVar, Literal

from pydantic import BaseModel, ConfigDict, Field, model_validator

DEFAULT_ESTIMATOR = "model"
"""The estimator of a section that names none (a supervised run's task may name another:
``TrainConfig._task_default_estimator``)."""


class SupervisorConfig(BaseModel):
    """The supervisor: the guide takes over near the edge of its estimated region of
    attraction (RoA) and keeps control until the state is well inside again (DESIGN.md).

    The settings every estimator shares. Each estimator adds its own in a subclass,
    registered by its ``estimator`` name (``register_supervisor_settings``); a run's
    ``supervisor`` section is the subclass its ``estimator`` names."""

    model_config = ConfigDict(frozen=True, extra="forbid", validate_default=True)

    summary: ClassVar[str] = ""
    """What the estimator is, in a sentence, for the ``estimator`` field's help
    (``estimator_help``); without one, the first paragraph of the class's docstring."""

    enabled: bool = Field(
        False, description="Supervise every step (collection and, see below, evaluation)."
    )
    guide: str | None = Field(
        None,
        description="The guide that takes over, by import path (package.module:name), "
        "undegraded; every estimate is fitted on it. None: the run's own guide "
        "(guidance.guide) where it names one, else the task's built-in guide. Name one here "
        "only to fall back to another controller than the one the run imitates.",
    )
    estimator: str = Field(
        DEFAULT_ESTIMATOR,
        description="The RoA estimator, by its registered name: in the JSON schema, what each "
        "registered one is (estimator_help).",
    )
    takeover_margin: float | None = Field(
        None,
        lt=1.0,
        description="The guide takes over when the estimate's margin (1 inside, 0 on its "
        "boundary) falls below this. None: the estimate's certified one-step margin, above "
        "which no single action can leave the estimate.",
    )
    release_margin: float = Field(
        0.8, gt=0.0, le=1.0, description="The guide hands back once the margin is this or more."
    )
    judge: Literal["action", "state"] | None = Field(
        None,
        description="What the takeover rule judges. 'action': the learner's proposed action, "
        "by the margin of where it leads ('model' with a lookahead: the state the model "
        "predicts after it; 'value': Q^G(s, a), the value of doing it and then following "
        "the guide; 'risk' and 'simulator': the risk of doing it, or a lookahead in the "
        "simulator after it); 'state': the margin of the state alone. None: 'action' for "
        "'model' with a lookahead, 'risk' and 'simulator', 'state' otherwise. The "
        "classifier can only judge the state.",
    )
    in_evaluation: bool = Field(
        True, description="Supervise the evaluation episodes too (the deployed system)."
    )

    @classmethod
    def json_schema_rules(cls, schema: dict[str, Any]) -> None:
        """Write into this section's JSON schema (its variant in a ``supervisor`` section's)
        what its validators check beyond the fields' own constraints, where JSON Schema
        can say it: a section of an estimator other than the default one names it (without
        ``estimator`` a section is the default's, whose settings these are not)."""
        if cls.model_fields["estimator"].default != DEFAULT_ESTIMATOR:
            schema["required"] = sorted({*schema.get("required", ()), "estimator"})
        schema["properties"]["estimator"]["description"] = estimator_help()
        # supervisor_section drops another estimator's setting at its default (a section
        # stored when one class held them all): allowed, at that value only.
        for settings in SUPERVISOR_SETTINGS.values():
            owner = settings.model_fields["estimator"].default
            for key, field in settings.model_fields.items():
                if key in cls.model_fields or key in schema["properties"]:
                    continue
                value = field.default
                # A const of None would be dropped from the OpenAPI document (FastAPI
                # leaves out None values): null is a type.
                only = (
                    {"type": "null"}
                    if value is None
                    else {"const": list(value) if isinstance(value, tuple) else value}
                )
                schema["properties"][key] = {
                    **only,
                    "description": f"A setting of estimator '{owner}': accepted here at "
                    "its default only, and dropped.",
                }
        schema["description"] = (
            f"{schema.get('description', '')} Also checked: takeover_margin, when a number, "
            "below release_margin (a comparison JSON Schema cannot state)."
        ).strip()

    @model_validator(mode="after")
    def _margins_ordered(self) -> SupervisorConfig:
        if self.takeover_margin is not None and self.takeover_margin >= self.release_margin:
            raise ValueError("takeover_margin must be below release_margin")
        return self

    @model_validator(mode="after")
    def _judge_possible(self) -> SupervisorConfig:
        refusal = self.cannot_judge_action()
        if self.judge == "action" and refusal is not None:
            raise ValueError(f"judge: {refusal}")
        return self

    def cannot_judge_action(self) -> str | None:
        """Why this estimate cannot judge the learner's action; None: it can."""
        return None

    def judges_action_by_default(self) -> bool:
        """What ``judge`` None means: judge the action (True) or the state."""
        return False

    @property
    def judges_action(self) -> bool:
        """What the takeover rule judges, with ``judge`` None resolved."""
        if self.judge is None:
            return self.judges_action_by_default()
        return self.judge == "action"


SUPERVISOR_SETTINGS: dict[str, type[SupervisorConfig]] = {}
"""The settings class of each estimator, by its ``estimator`` name."""


def register_supervisor_settings(settings: type[SupervisorConfig]) -> type[SupervisorConfig]:
    """Make ``settings`` the section of the estimator its ``estimator`` default names."""
    name = settings.model_fields["estimator"].default
    if not isinstance(name, str) or not name:
        raise ValueError(f"{settings.__name__} names no estimator (its 'estimator' default)")
    known = SUPERVISOR_SETTINGS.get(name)
    if known is not None and known is not settings:
        raise ValueError(f"estimator '{name}' already has its settings: {known.__name__}")
    SUPERVISOR_SETTINGS[name] = settings
    return settings


def unregister_supervisor_settings(name: str) -> None:
    """Remove an estimator's settings (a test's toy entry); unknown names raise KeyError."""
    del SUPERVISOR_SETTINGS[name]


def settings_of(name: str) -> type[SupervisorConfig]:
    """The settings of the estimator ``name``; ValueError where none are registered."""
    settings = SUPERVISOR_SETTINGS.get(name)
    if settings is None:
        raise ValueError(unknown_estimator(name))
    return settings


def unknown_estimator(name: Any) -> str:
    """Why no settings are registered for ``name``: it is not one of those registered, or
    none are, in a process that has not imported ``supervisor.estimators``."""
    if not SUPERVISOR_SETTINGS:
        return (
            f"{name!r} is not registered, nor is any RoA estimator: import "
            "supervisor.estimators (which registers the built-in ones) before building a config"
        )
    return f"{name!r} is not one of {', '.join(sorted(SUPERVISOR_SETTINGS))}"


def default_supervisor() -> SupervisorConfig:
    """A ``supervisor`` section that names nothing: the default estimator's, its defaults."""
    return settings_of(DEFAULT_ESTIMATOR)()


def estimator_help() -> str:
    """What each registered estimator is, for the ``estimator`` field's help."""
    parts = []
    for name, settings in SUPERVISOR_SETTINGS.items():
        about = " ".join((settings.summary or (settings.__doc__ or "").split("\n\n")[0]).split())
        parts.append(f"'{name}': {about}" if about else f"'{name}'.")
    return (
        f"{' '.join(parts)} A supervised run that names none uses its task's (the task "
        "registry's supervisor_estimator)."
    )
