"""What a job may ask of the service's machine: its caps, each a service setting, checked
when a job is submitted and written into the OpenAPI schema, so that the schema says
what the service takes.

A cap protects the machine the service runs on (a fuzzed or mistyped spec must not start
54 simulator processes, or allocate networks of a billion weights); ``shepherd train``
on a user's own machine has none of them.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any, Literal

from service.rest.errors import Problem
from service.rest.models import JobCreate
from service.settings import ServiceSettings


@dataclass(frozen=True)
class Limit:
    """One cap: the spec field it bounds, the setting that holds it, and what it bounds
    (the value, each item of a list, or the list's length)."""

    field: str
    """Dotted, as errors name fields: ``td3.batch_size``."""
    setting: str
    of: Literal["value", "items", "length"] = "value"

    def cap(self, settings: ServiceSettings) -> int:
        return int(getattr(settings, self.setting))

    def excess(self, value: Any, cap: int) -> str | None:
        """What is over the cap in ``value``, or None."""
        if self.of == "length":
            return f"{len(value)} layers" if len(value) > cap else None
        if self.of == "items":
            over = [w for w in value if w > cap]
            return f"a width of {over[0]}" if over else None
        return str(value) if value is not None and value > cap else None


LIMITS: tuple[Limit, ...] = (
    Limit("workers", "max_workers_per_job"),
    Limit("td3.hidden", "max_hidden_layers", of="length"),
    Limit("td3.hidden", "max_layer_width", of="items"),
    Limit("td3.batch_size", "max_batch_size"),
    Limit("replay.capacity", "max_replay_capacity"),
)


def _value(body: JobCreate, field: str) -> Any:
    node: Any = body
    for part in field.split("."):
        node = getattr(node, part)
    return node


def check_limits(body: JobCreate, settings: ServiceSettings) -> None:
    """Refuse (422) a job over one of the service's caps, naming the field, the cap and
    the setting that holds it."""
    for limit in LIMITS:
        cap = limit.cap(settings)
        excess = limit.excess(_value(body, limit.field), cap)
        if excess is not None:
            what = {"value": "", "items": " per layer", "length": " layers"}[limit.of]
            raise Problem(
                422,
                f"{limit.field}: {excess} is over this service's cap of {cap}{what} "
                f"(setting {limit.setting})",
            )


_KEYWORD = {"value": "maximum", "items": "maximum", "length": "maxItems"}


def document_limits(openapi: dict[str, Any], settings: ServiceSettings) -> None:
    """Write each cap into the request schema of ``POST /jobs`` (``JobCreate`` and the
    sections it refers to), where the field's own bounds are."""
    schemas = openapi["components"]["schemas"]
    for limit in LIMITS:
        node: dict[str, Any] = schemas["JobCreate"]
        for part in limit.field.split("."):
            node = _resolved(schemas, node)["properties"][part]
        for typed in _alternatives(schemas, node):
            if limit.of == "items":
                typed = typed["items"]
            typed[_KEYWORD[limit.of]] = min(
                limit.cap(settings), typed.get(_KEYWORD[limit.of], limit.cap(settings))
            )


def _resolved(schemas: dict[str, Any], node: dict[str, Any]) -> dict[str, Any]:
    ref = node.get("$ref")
    return schemas[ref.rsplit("/", 1)[-1]] if ref else node


def _alternatives(schemas: dict[str, Any], node: dict[str, Any]) -> list[dict[str, Any]]:
    """The schemas of a field that take a value of its type (not ``null``)."""
    options = node.get("anyOf", [node])
    return [_resolved(schemas, o) for o in options if o.get("type") != "null"]
