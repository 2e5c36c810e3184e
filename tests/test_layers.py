"""The import graph points down the layers (DESIGN.md, "Layout"): a module of one layer
imports its own layer or the layers below, never one above; the REST app never imports
the job code; ``agent/`` learns from arrays and imports no simulator, transport or web
framework.

Read from the source with ``ast``, every import statement at any depth counts: at module
level, inside a function (a deferred import still couples the two layers), and under
``if TYPE_CHECKING:`` too. A type-only import is counted because the type it names is part
of the importing module's interface: a layer that needs a type from above it depends on
that layer all the same, and the type belongs in the lower layer (or a protocol there).
"""

from __future__ import annotations

import ast
from collections.abc import Iterable
from dataclasses import dataclass
from functools import cache
from pathlib import Path, PurePosixPath

import pytest

ROOT = Path(__file__).resolve().parent.parent

LAYERS = ("controllers", "agent", "supervisor", "service", "clients", "bench")
"""Lowest first: each may import those before it in this tuple, and itself."""

REST = PurePosixPath("service/rest")
JOB_CODE = "service.runs"

AGENT_FORBIDDEN = ("gymnasium", "zenoh", "fastapi")


@dataclass(frozen=True)
class Import:
    file: PurePosixPath
    line: int
    module: str
    """The dotted name imported, relative imports resolved; for ``from m import n``, both
    ``m`` and ``m.n`` (``n`` may be a submodule) are recorded."""

    def __str__(self) -> str:
        return f"{self.file}:{self.line}: imports {self.module}"


def imports_in(source: str, file: PurePosixPath) -> list[Import]:
    """Every import in ``source``, the text of ``file`` (a path from the repository root)."""
    found = []
    for node in ast.walk(ast.parse(source, str(file))):
        if isinstance(node, ast.Import):
            found += [Import(file, node.lineno, alias.name) for alias in node.names]
        elif isinstance(node, ast.ImportFrom):
            if node.level:
                # A module's package is its directory, for __init__.py and any other file.
                package = file.parent.parts[: len(file.parent.parts) - (node.level - 1)]
                base = ".".join([*package, *([node.module] if node.module else [])])
            else:
                base = node.module or ""
            found.append(Import(file, node.lineno, base))
            found += [Import(file, node.lineno, f"{base}.{a.name}") for a in node.names]
    return found


@cache
def all_imports() -> tuple[Import, ...]:
    found: list[Import] = []
    for layer in LAYERS:
        for path in sorted((ROOT / layer).rglob("*.py")):
            file = PurePosixPath(path.relative_to(ROOT).as_posix())
            found += imports_in(path.read_text(encoding="utf-8"), file)
    return tuple(found)


def one_per_statement(imports: Iterable[Import]) -> list[Import]:
    """The first of each statement's imports per top-level package: ``from m import n``
    reported as ``m`` alone, not again as ``m.n``."""
    first: dict[tuple[PurePosixPath, int, str], Import] = {}
    for imp in imports:
        first.setdefault((imp.file, imp.line, imp.module.split(".")[0]), imp)
    return sorted(first.values(), key=lambda imp: (imp.file, imp.line, imp.module))


def upward(imports: Iterable[Import]) -> list[str]:
    """The imports of a layer above the importing file's, each with both layers named."""
    rank = {layer: i for i, layer in enumerate(LAYERS)}

    def above(imp: Import) -> bool:
        target = imp.module.split(".")[0]
        return target in rank and rank[target] > rank[imp.file.parts[0]]

    return [
        f"{imp} ({imp.file.parts[0]} is below {imp.module.split('.')[0]})"
        for imp in one_per_statement(filter(above, imports))
    ]


def report(offenders: list[str]) -> str:
    return f"{len(offenders)} offending import(s):\n" + "\n".join(offenders)


def test_every_layer_is_scanned():
    # A layer renamed or moved would otherwise pass every check below with nothing read.
    files = {imp.file.parts[0] for imp in all_imports()}
    assert files == set(LAYERS)


def test_the_scan_finds_nested_relative_and_type_only_imports():
    source = (
        "from typing import TYPE_CHECKING\n"
        "if TYPE_CHECKING:\n"
        "    from ...runs.compose import supervisor_for\n"
        "def handler():\n"
        "    import clients.cli\n"
        "from .. import jobs\n"
        "from . import models\n"
    )
    found = imports_in(source, PurePosixPath("service/rest/routes/jobs.py"))
    modules = {(imp.line, imp.module) for imp in found}
    assert {
        (3, "service.runs.compose"),
        (5, "clients.cli"),
        (6, "service.rest.jobs"),
        (7, "service.rest.routes.models"),
    } <= modules
    assert upward(found) == [
        "service/rest/routes/jobs.py:5: imports clients.cli (service is below clients)"
    ]
    package_init = imports_in("from .kinds import x\n", PurePosixPath("supervisor/__init__.py"))
    assert {imp.module for imp in package_init} == {"supervisor.kinds", "supervisor.kinds.x"}


def test_no_layer_imports_one_above_it():
    offenders = upward(all_imports())
    assert not offenders, report(offenders)


def test_the_rest_app_never_imports_the_job_code():
    def job_code(imp: Import) -> bool:
        return imp.file.is_relative_to(REST) and (
            imp.module == JOB_CODE or imp.module.startswith(JOB_CODE + ".")
        )

    # Filtered first: ``from service import runs`` is a match as ``service.runs`` only.
    offenders = [str(imp) for imp in one_per_statement(filter(job_code, all_imports()))]
    assert not offenders, report(offenders)


@pytest.mark.parametrize("package", AGENT_FORBIDDEN)
def test_agent_imports_no_simulator_transport_or_web_framework(package):
    # Direct imports only: agent/ reaches gymnasium through controllers/ (the layer below,
    # which makes the tasks), and that is allowed.
    def forbidden(imp: Import) -> bool:
        return imp.file.parts[0] == "agent" and imp.module.split(".")[0] == package

    offenders = [str(imp) for imp in one_per_statement(filter(forbidden, all_imports()))]
    assert not offenders, report(offenders)
