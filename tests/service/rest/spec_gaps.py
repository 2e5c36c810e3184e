"""What a job spec's OpenAPI schema cannot say, for the schemathesis runs: the tasks and
guides a service knows, and one comparison of two fields."""

from __future__ import annotations

from typing import Any

MARGINS_GAP = (
    "takeover_margin below release_margin: a comparison of two fields, which JSON Schema "
    "cannot state (the supervisor section's schema says it in its description)"
)
"""The one rule of a spec that its schema cannot carry: a case that breaks it is left out
by the schemathesis runs (``test_openapi.py``, and the CLI's through
``schemathesis_hooks.py``)."""


def within_known_gaps(body: dict[str, Any]) -> dict[str, Any] | None:
    """A generated body made one the schema fully describes, or None to leave it out.

    The schema cannot list the tasks (any goal task gymnasium registers) or the guides
    (any ``module:name`` of an allowed module): a task it allows is made a known one, a
    guide the built-in one. A supervisor section whose margins break ``MARGINS_GAP`` is left
    out. The rest of the body is checked as drawn."""
    if isinstance(body.get("task"), str) and body["task"]:
        body["task"] = "FetchReach-v4"
    guidance = body.get("guidance")
    if isinstance(guidance, dict) and isinstance(guidance.get("guide"), str):
        guidance["guide"] = None  # nor the guides: the task's built-in one
    section = body.get("supervisor")
    if isinstance(section, dict):
        takeover, release = section.get("takeover_margin"), section.get("release_margin", 0.8)
        numbers = all(
            isinstance(m, (int, float)) and not isinstance(m, bool) for m in (takeover, release)
        )
        if numbers and takeover >= release:
            return None
    return body
