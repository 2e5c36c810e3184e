"""A report of sizes: the longest modules, classes and functions of each package.

    python scripts/sizes.py [ROOT]       # lines by the ast's spans; always exits 0

A guide to where a reader might look for a seam, not a gate: code is split where the
design has one (a state machine from its shell), never to meet a line count.
"""

from __future__ import annotations

import ast
import sys
from pathlib import Path

PACKAGES = ("agent", "controllers", "supervisor", "service", "clients")
KINDS = {"module": "modules", "class": "classes", "function": "functions"}
LARGEST = 5
"""How many of each kind the report lists across all packages."""


def sizes(path: Path, root: Path) -> list[tuple[str, str, int]]:
    """``(kind, name, lines)`` for the module at ``path`` and each class and function in it,
    named from ``root``."""
    text = path.read_text()
    where = path.relative_to(root).as_posix()
    found = [("module", where, len(text.splitlines()))]
    for node in ast.walk(ast.parse(text)):
        if isinstance(node, ast.ClassDef):
            kind = "class"
        elif isinstance(node, ast.FunctionDef | ast.AsyncFunctionDef):
            kind = "function"
        else:
            continue
        end = node.end_lineno or node.lineno
        found.append((kind, f"{where}:{node.name}", end - node.lineno + 1))
    return found


def report(root: Path) -> list[str]:
    """Per package, its longest module, class and function; then the ``LARGEST`` longest
    of each kind across the packages."""
    lines = []
    everything: dict[str, list[tuple[int, str]]] = {kind: [] for kind in KINDS}
    for package in PACKAGES:
        longest = dict.fromkeys(KINDS, (0, ""))
        for path in sorted((root / package).rglob("*.py")):
            for kind, name, length in sizes(path, root):
                longest[kind] = max(longest[kind], (length, name))
                everything[kind].append((length, name))
        lines.append(
            f"{package:12s} " + "  ".join(f"{k} {n} ({w})" for k, (n, w) in longest.items())
        )
    for kind, plural in KINDS.items():
        top = sorted(everything[kind], reverse=True)[:LARGEST]
        lines.append(f"largest {plural}: " + ", ".join(f"{name} ({n})" for n, name in top))
    return lines


if __name__ == "__main__":
    print("\n".join(report(Path(sys.argv[1]) if len(sys.argv) > 1 else Path("."))))
