"""The longest module, class and function of each package, and what passes the limits.

    python scripts/sizes.py          # lines by the ast's spans; limits 450 / 200 / 80

Sizes a reader can hold: no module over 450 lines, no class over 200, no function over 80.
"""

from __future__ import annotations

import ast
import sys
from pathlib import Path

PACKAGES = ("agent", "controllers", "supervisor", "service", "clients")
LIMITS = {"module": 450, "class": 200, "function": 80}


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


def main(root: Path) -> int:
    over = []
    for package in PACKAGES:
        longest = dict.fromkeys(LIMITS, (0, ""))
        for path in sorted((root / package).rglob("*.py")):
            for kind, name, lines in sizes(path, root):
                longest[kind] = max(longest[kind], (lines, name))
                if lines > LIMITS[kind]:
                    over.append(f"{kind} {name} {lines}")
        print(f"{package:12s} " + "  ".join(f"{k} {n} ({w})" for k, (n, w) in longest.items()))
    print("over the limits:", ", ".join(over) or "none")
    return 1 if over else 0


if __name__ == "__main__":
    sys.exit(main(Path(sys.argv[1]) if len(sys.argv) > 1 else Path(".")))
