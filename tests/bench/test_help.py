"""Every bench script answers ``--help``, run as its docstring says (``python bench/x.py``
from the repository root): its usage and its own options, exit 0, whether or not the
optional stable-baselines3 (the ``bench`` extra) is installed."""

from __future__ import annotations

import ast
import os
import re
import subprocess
import sys
from collections.abc import Callable, Iterator
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[2]
BENCH = ROOT / "bench"

HELP_TIMEOUT_S = 60
"""A script's imports (torch, MuJoCo) take seconds; a minute means something hangs."""


def runs_as_a_script(tree: ast.Module) -> bool:
    """Whether the module has an ``if __name__ == "__main__":`` block."""
    return any(
        isinstance(node, ast.If)
        and isinstance(node.test, ast.Compare)
        and isinstance(node.test.left, ast.Name)
        and node.test.left.id == "__name__"
        and any(
            isinstance(c, ast.Constant) and c.value == "__main__" for c in node.test.comparators
        )
        for node in tree.body
    )


def options_of(tree: ast.Module) -> list[str]:
    """The option strings its ``add_argument`` calls name (``--task``, ``-o``)."""
    return [
        arg.value
        for node in ast.walk(tree)
        if isinstance(node, ast.Call)
        and isinstance(node.func, ast.Attribute)
        and node.func.attr == "add_argument"
        for arg in node.args
        if isinstance(arg, ast.Constant)
        and isinstance(arg.value, str)
        and arg.value.startswith("-")
    ]


def names_option(text: str, option: str) -> bool:
    """Whether ``text`` names ``option`` whole: ``--task`` is not named by ``--tasks``."""
    return re.search(rf"(?<![\w-]){re.escape(option)}(?![\w-])", text) is not None


TREES = {
    path.name: ast.parse(path.read_text(encoding="utf-8")) for path in sorted(BENCH.glob("*.py"))
}
SCRIPTS = [name for name, tree in TREES.items() if runs_as_a_script(tree)]


def run_help(script: str) -> subprocess.CompletedProcess[str]:
    # The interpreter running the tests: the project's virtualenv, as the scripts are run.
    return subprocess.run(
        [sys.executable, f"bench/{script}", "--help"],
        cwd=ROOT,
        capture_output=True,
        text=True,
        timeout=HELP_TIMEOUT_S,
    )


@pytest.fixture(scope="module")
def help_of() -> Iterator[Callable[[str], subprocess.CompletedProcess[str]]]:
    """``--help``'s result, by script name. In one process the scripts are started two at
    a time (the suite's two cores) as soon as the first test asks, so the file takes half
    the time of one after another; under xdist the two workers already run two tests at
    once, and prefetching would start every script in each of them."""
    if os.environ.get("PYTEST_XDIST_WORKER"):
        yield run_help
        return
    with ThreadPoolExecutor(max_workers=2) as pool:
        started = {script: pool.submit(run_help, script) for script in SCRIPTS}
        yield lambda script: started[script].result()


def test_the_scripts_are_found():
    # A layout change that left the glob empty would otherwise pass with nothing run.
    assert {"throughput.py", "transport.py", "fetch_step.py"} <= set(SCRIPTS)


@pytest.mark.parametrize("script", SCRIPTS)
def test_help(script, help_of):
    result = help_of(script)
    assert result.returncode == 0, result.stderr[-2000:]
    assert result.stdout.startswith(f"usage: {script}"), result.stdout[:500]
    options = options_of(TREES[script])
    assert options, f"{script} adds no options of its own with add_argument"
    missing = [option for option in options if not names_option(result.stdout, option)]
    assert not missing, f"--help of {script} does not name {missing}:\n{result.stdout}"
