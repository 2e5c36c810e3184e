"""A run config's ``supervisor`` section as one field: validated as, and dumped with, the
settings of the estimator it names (``agent.supervisor_config``), whichever are registered.

A section stored by a version that kept every estimator's settings in one flat class
still loads with the same meaning; its JSON schema is any registered estimator's settings.
"""

from __future__ import annotations

import json
from typing import Annotated, Any

from pydantic import (
    BeforeValidator,
    GetJsonSchemaHandler,
    SerializeAsAny,
    ValidationError,
    ValidationInfo,
)
from pydantic.json_schema import JsonSchemaValue
from pydantic_core import CoreSchema, PydanticCustomError

from agent.supervisor_config import (
    DEFAULT_ESTIMATOR,
    SUPERVISOR_SETTINGS,
    SupervisorConfig,
    unknown_estimator,
)


def _is_default(value: Any, default: Any) -> bool:
    """Whether a stored value is a field's default (JSON holds a tuple as a list)."""
    if isinstance(default, tuple) and isinstance(value, list):
        value = tuple(value)
    return bool(value == default)


def _other_estimators_setting(key: str, own: type[SupervisorConfig]) -> tuple[str, Any] | None:
    """``(estimator, default)`` when ``key`` is a setting of another estimator only."""
    if key in own.model_fields:
        return None
    for name, settings in SUPERVISOR_SETTINGS.items():
        if key in settings.model_fields:
            return name, settings.model_fields[key].default
    return None


def _section_error(key: str, message: str, value: Any) -> ValidationError:
    return ValidationError.from_exception_data(
        "SupervisorConfig",
        [{"type": PydanticCustomError("supervisor", message), "loc": (key,), "input": value}],
    )


def supervisor_section(value: Any, info: ValidationInfo) -> Any:
    """The settings of the estimator a ``supervisor`` section names, validated.

    A section stored by a version that kept every estimator's settings in one flat class
    still loads with the same meaning: another estimator's setting at its default is
    dropped; one that is not is refused, named. A section read from JSON is validated as
    JSON, strictly, as the REST API reads a spec (``false`` is not a number); one read
    from Python (``--set``, ``config.json`` once parsed) is validated lax."""
    if isinstance(value, SupervisorConfig):
        if SUPERVISOR_SETTINGS.get(value.estimator) is type(value):
            return value
        value = value.model_dump()
    if not isinstance(value, dict):
        return value  # refused, with its type, as a SupervisorConfig
    name = value.get("estimator", DEFAULT_ESTIMATOR)
    settings = SUPERVISOR_SETTINGS.get(name) if isinstance(name, str) else None
    if settings is None:
        raise _section_error("estimator", unknown_estimator(name), name)
    kept = {}
    for key, setting in value.items():
        other = _other_estimators_setting(key, settings)
        if other is None:
            kept[key] = setting
        elif not _is_default(setting, other[1]):
            message = f"a setting of estimator '{other[0]}', not of '{name}'"
            raise _section_error(key, message, setting)
    if info.mode == "json":
        return settings.model_validate_json(json.dumps(kept), strict=True)
    return settings.model_validate(kept)


def switched_supervisor(section: dict[str, Any], estimator: Any) -> dict[str, Any]:
    """A dumped ``supervisor`` section switched to ``estimator``: the shared settings kept,
    the new estimator's own at their defaults (so that overrides of them apply)."""
    settings = SUPERVISOR_SETTINGS.get(estimator) if isinstance(estimator, str) else None
    shared = {k: v for k, v in section.items() if k in SupervisorConfig.model_fields}
    if settings is None:
        return {**shared, "estimator": estimator}  # refused, named, when validated
    return {**settings.model_construct().model_dump(), **shared, "estimator": estimator}


class _RegisteredSettingsSchema:
    """The JSON schema of a ``supervisor`` section: any registered estimator's settings."""

    def __get_pydantic_json_schema__(
        self, core_schema: CoreSchema, handler: GetJsonSchemaHandler
    ) -> JsonSchemaValue:
        variants = []
        for settings in SUPERVISOR_SETTINGS.values():
            variant = handler(settings.__pydantic_core_schema__)
            settings.json_schema_rules(handler.resolve_ref_schema(variant))
            variants.append(variant)
        return {"anyOf": variants}


SupervisorSection = Annotated[
    SerializeAsAny[SupervisorConfig],
    BeforeValidator(supervisor_section),
    _RegisteredSettingsSchema(),
]
"""A ``supervisor`` section: validated as, and dumped with, the settings of its estimator."""
