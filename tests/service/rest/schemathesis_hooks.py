"""Hooks for ``schemathesis run`` (``SCHEMATHESIS_HOOKS=tests.service.rest.schemathesis_hooks``):
each generated job spec made one its schema fully describes (``spec_gaps``), as
``test_openapi.py`` does for its own cases. Case hooks, which every phase applies (the
coverage phase's cases too)."""

from __future__ import annotations

import copy
from typing import Any

import schemathesis

from tests.service.rest.spec_gaps import within_known_gaps


@schemathesis.hook
def filter_case(context: Any, case: Any) -> bool:
    body = case.body
    return not isinstance(body, dict) or within_known_gaps(copy.deepcopy(body)) is not None


@schemathesis.hook
def map_case(context: Any, case: Any) -> Any:
    if isinstance(case.body, dict):
        case.body = within_known_gaps(case.body) or case.body
    return case
