"""Curves of several jobs against env steps, for the dashboard's compare view.

Each job gives a series per metric (its rows as the run wrote them). The seeds of a group
(same task, method, guide and supervisor) are aggregated as the paper's figures are: the
mean over seeds +- 1 standard deviation (over the seeds present, ``ddof=0``) at each step
of a grid common to the group. Seeds do not log at exactly the same env steps (a round
ends on whole episodes, so a round or an evaluation lands up to an episode past its
nominal step), so each seed is read off its own series at the grid's steps by linear
interpolation; a seed counts at a step within half a grid step of the steps it logged
(held at its first or last value there), and not beyond: a seed that has run less than
another adds nothing to the steps it has not reached, and ``n`` says how many seeds did.
"""

from __future__ import annotations

import csv
import io
import math
from collections.abc import Iterable
from dataclasses import dataclass
from typing import Any

import numpy as np


@dataclass(frozen=True)
class Metric:
    """A curve the compare view draws: which rows log it, and which schedule setting
    spaces those rows (the group's grid step)."""

    kind: str
    spacing: str


METRICS: dict[str, Metric] = {
    "success_rate": Metric("eval", "eval_every"),
    "bc_loss": Metric("train", "train_every"),
    "qfilter_fraction": Metric("train", "train_every"),
    "takeover_fraction": Metric("train", "train_every"),
    "safety_violations_total": Metric("train", "train_every"),
}
"""The curves by name, the rows' own keys."""


@dataclass(frozen=True)
class Series:
    """One job's values of one metric, by env step (increasing)."""

    env_steps: tuple[int, ...]
    values: tuple[float, ...]


@dataclass(frozen=True)
class Band:
    """A group's mean and standard deviation over its seeds, and how many seeds count,
    at each step of its grid."""

    env_steps: tuple[int, ...]
    mean: tuple[float, ...]
    std: tuple[float, ...]
    n: tuple[int, ...]


def series_of(rows: Iterable[dict[str, Any]], metric: str) -> Series:
    """The metric's values in ``rows``, one per env step (the last, if a step repeats)."""
    kind = METRICS[metric].kind
    by_step: dict[int, float] = {}
    for row in rows:
        value = row.get(metric)
        if row.get("kind") == kind and value is not None:
            by_step[int(row["env_steps"])] = float(value)
    steps = sorted(by_step)
    return Series(tuple(steps), tuple(by_step[s] for s in steps))


def group_label(spec: dict[str, Any]) -> str:
    """What the seeds of one group share: task, method, guide and supervisor."""
    supervisor = spec.get("supervisor") or {}
    parts = [str(spec["task"]), str(spec["method"])]
    guide = (spec.get("guidance") or {}).get("guide")
    if guide:
        parts.append(f"guide {guide}")
    parts.append(f"supervisor {supervisor['estimator'] if supervisor.get('enabled') else 'off'}")
    return " · ".join(parts)


def grid_of(series: list[Series], step: int) -> np.ndarray:
    """The group's steps: the multiples of ``step`` from half a step before the first
    logged step to before the last, and the last itself (a run's final evaluation)."""
    first = min(s.env_steps[0] for s in series)
    last = max(s.env_steps[-1] for s in series)
    k0 = max(1, math.ceil((first - step / 2) / step))
    inner = np.arange(k0, math.ceil(last / step), dtype=np.int64) * step
    return np.unique(np.append(inner, last))


def aggregate(series: list[Series], step: int) -> Band:
    """The mean +- 1 std over ``series`` (the seeds of a group) on their common grid."""
    logged = [s for s in series if s.env_steps]
    if not logged:
        return Band((), (), (), ())
    if step < 1:
        raise ValueError(f"the grid step must be at least 1 env step, got {step}")
    grid = grid_of(logged, step)
    values = np.empty((len(logged), len(grid)))
    present = np.empty((len(logged), len(grid)), dtype=bool)
    for i, s in enumerate(logged):
        xs = np.asarray(s.env_steps, dtype=np.float64)
        values[i] = np.interp(grid, xs, np.asarray(s.values, dtype=np.float64))
        present[i] = (grid >= xs[0] - step / 2) & (grid <= xs[-1] + step / 2)
    n = present.sum(axis=0)
    keep = n > 0
    values, present, n = values[:, keep], present[:, keep], n[keep]
    mean = np.where(present, values, 0.0).sum(axis=0) / n
    std = np.sqrt(np.where(present, (values - mean) ** 2, 0.0).sum(axis=0) / n)
    return Band(
        tuple(int(x) for x in grid[keep]),
        tuple(float(m) for m in mean),
        tuple(float(s) for s in std),
        tuple(int(c) for c in n),
    )


def bands_csv(groups: Iterable[tuple[str, dict[str, Band]]]) -> str:
    """``group,metric,env_steps,mean,std,n``: every number of every band."""
    out = io.StringIO()
    writer = csv.writer(out, lineterminator="\n")
    writer.writerow(["group", "metric", "env_steps", "mean", "std", "n"])
    for label, bands in groups:
        for metric, band in bands.items():
            for row in zip(band.env_steps, band.mean, band.std, band.n, strict=True):
                writer.writerow([label, metric, row[0], repr(row[1]), repr(row[2]), row[3]])
    return out.getvalue()


def series_csv(jobs: Iterable[tuple[str, str, dict[str, Series]]]) -> str:
    """``job_id,group,metric,env_steps,value``: every logged value of every job."""
    out = io.StringIO()
    writer = csv.writer(out, lineterminator="\n")
    writer.writerow(["job_id", "group", "metric", "env_steps", "value"])
    for job_id, label, curves in jobs:
        for metric, s in curves.items():
            for step, value in zip(s.env_steps, s.values, strict=True):
                writer.writerow([job_id, label, metric, step, repr(value)])
    return out.getvalue()
