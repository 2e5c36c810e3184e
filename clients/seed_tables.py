"""Per-seed tables of an experiment grid, in Markdown: what a reader checks a figure's
mean +- std against.

One table per task and sweep point: a row per (method, seed) with the test success at up to
seven evaluations (the first, the last and evenly between), the filter fraction's mean per
sixth of the budget, and the unsafe test episodes summed over every evaluation; then each
method's mean +- std over its seeds at the last evaluation they all reached.
"""

from __future__ import annotations

from collections import defaultdict
from pathlib import Path
from typing import Any

import numpy as np

from agent.run_dir import RunDirectory
from service.runs.experiment import Cell

SHOWN_EVALUATIONS = 7
FRACTION_BINS = 6


def _steps(n: int) -> str:
    return f"{n / 1000:g}k" if n >= 1000 else str(n)


def chosen_evaluations(steps: list[int]) -> list[int]:
    """Up to ``SHOWN_EVALUATIONS`` of ``steps`` (sorted): the first, the last, evenly between."""
    if len(steps) <= SHOWN_EVALUATIONS:
        return steps
    picks = np.linspace(0, len(steps) - 1, SHOWN_EVALUATIONS).round().astype(int)
    return [steps[i] for i in sorted(set(picks.tolist()))]


def filter_fraction_bins(rows: list[dict[str, Any]], budget: int) -> list[float | None]:
    """The mean filter fraction of the training rounds in each sixth of ``budget``."""
    width = budget / FRACTION_BINS
    bins: list[list[float]] = [[] for _ in range(FRACTION_BINS)]
    for r in rows:
        if r.get("kind") == "train" and r.get("qfilter_fraction") is not None:
            k = min(int((int(r["env_steps"]) - 1) // width), FRACTION_BINS - 1)
            bins[k].append(float(r["qfilter_fraction"]))
    return [float(np.mean(b)) if b else None for b in bins]


Rows = list[dict[str, Any]]


def read_rows(cells: list[Cell]) -> dict[Path, Rows]:
    """Each run's metrics rows, read once for every figure and table of a render."""
    return {
        c.run_dir: RunDirectory(c.run_dir).read_metrics()
        for c in cells
        if (c.run_dir / "metrics.jsonl").exists()
    }


def success_by_step(rows: Rows) -> dict[int, float]:
    """A run's test success by env step, from its evaluation rows."""
    return {
        int(r["env_steps"]): float(r["success_rate"])
        for r in rows
        if r.get("kind") == "eval" and r.get("success_rate") is not None
    }


def _row(cell: Cell, rows: list[dict[str, Any]], shown: list[int]) -> str:
    evals = {int(r["env_steps"]): r for r in rows if r.get("kind") == "eval"}
    success = []
    for step in shown:
        value = evals.get(step, {}).get("success_rate")
        success.append("-" if value is None else f"{value:.2f}")
    if success and success[-1] != "-":
        success[-1] = f"**{success[-1]}**"
    fractions = filter_fraction_bins(rows, cell.cfg.steps)
    fraction = " ".join("-" if f is None else f"{f:.2f}" for f in fractions)
    if all(f is None for f in fractions):
        fraction = ""
    unsafe = sum(int(r.get("safety_violations") or 0) for r in evals.values())
    return f"| {cell.variant} | {cell.seed} | {' '.join(success)} | {fraction} | {unsafe} |"


def _summary(members: list[tuple[Cell, list[dict[str, Any]]]]) -> str:
    """``variant mean +- std (n seeds)`` at the last evaluation every seed of it reached."""
    by_variant: dict[str, list[dict[int, float]]] = defaultdict(list)
    for cell, rows in members:
        by_variant[cell.variant].append(success_by_step(rows))
    parts = []
    for variant, per_seed in by_variant.items():
        shared = set.intersection(*(set(p) for p in per_seed))
        if not shared:
            continue
        last = max(shared)
        values = np.array([p[last] for p in per_seed])
        parts.append(
            f"{variant} {values.mean():.2f} +- {values.std():.2f} at {_steps(last)} "
            f"({len(values)} seed{'s' if len(values) > 1 else ''})"
        )
    return "Test success, mean +- std over the seeds: " + "; ".join(parts) + "."


def seed_tables(cells: list[Cell], rows_of: dict[Path, Rows] | None = None) -> str:
    """The Markdown of every task's (and sweep point's) table; empty if no run has rows.

    ``rows_of`` is ``read_rows(cells)`` where the caller has it already.
    """
    rows_of = read_rows(cells) if rows_of is None else rows_of
    groups: dict[tuple[str, str], list[tuple[Cell, Rows]]] = defaultdict(list)
    for c in cells:
        if rows := rows_of.get(c.run_dir):
            sweep = "" if c.sweep is None else f" {c.sweep[0]}={c.sweep[1]}"
            groups[(c.task, sweep)].append((c, rows))
    parts = []
    for (task, sweep), members in groups.items():
        steps = sorted(
            {int(r["env_steps"]) for _, rows in members for r in rows if r.get("kind") == "eval"}
        )
        shown = chosen_evaluations(steps)
        width = _steps(round(members[0][0].cfg.steps / FRACTION_BINS))
        parts += [
            f"## {task}{sweep}",
            "",
            f"| method | seed | test success at {', '.join(map(_steps, shown))} "
            f"| filter fraction, mean per {width} | unsafe test episodes, all evaluations |",
            "| --- | --- | --- | --- | --- |",
            *(_row(c, rows, shown) for c, rows in members),
            "",
            _summary(members),
            "",
        ]
    return "\n".join(parts)


def write_seed_tables(
    cells: list[Cell], path: Path, rows_of: dict[Path, Rows] | None = None
) -> Path | None:
    text = seed_tables(cells, rows_of)
    if not text:
        return None
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(text)
    return path
