"""The paper's figures from an experiment grid, as PNG with the numbers behind them as CSV.

- Figure 1 (per task): test success rate, BC loss and the filter fraction (the share of
  each minibatch where the BC indicator is true) against env steps; methods overlaid,
  mean +- 1 std over seeds.
- Figure 2: each ablation against its counterpart (qfilter without BC against qfilter,
  naive with Q^G initialisation against naive), with the unguided method's curve where
  the grid ran it: the paper's "a level comparable to having no guiding controller".
- The proficiency sweep (`clients/sweep_figure.py`).
"""

from __future__ import annotations

import csv
from collections import defaultdict
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from agent.guidance import methods
from clients.figure_png import pyplot, save_figure
from clients.seed_tables import Rows, read_rows, success_by_step, write_seed_tables
from clients.sweep_figure import render_sweep
from service.runs.experiment import Cell, GridSpec, ablation_of, variants

METRICS = {
    "success_rate": "test success rate",
    "bc_loss": "BC loss (sum over the batch)",
    "qfilter_fraction": "filter fraction",
}


def main_variants() -> tuple[str, ...]:
    """The variants of figure 1: every registered method, without its ablations."""
    return tuple(v.name for v in variants().values() if v.ablation_of is None)


def unguided_variants() -> tuple[str, ...]:
    """The methods that train without a guide: figure 2's floor."""
    return tuple(f.name for f in methods() if not f.needs_guide)


@dataclass(frozen=True)
class Series:
    task: str
    variant: str
    sweep: str
    metric: str
    seeds: tuple[int, ...]
    env_steps: np.ndarray
    mean: np.ndarray
    std: np.ndarray


def _bin_width(cell: Cell) -> int:
    """About 40 points per curve, never finer than one training round."""
    return max(cell.cfg.schedule.train_every, cell.cfg.steps // 40)


def _per_seed(cell: Cell, rows: list[dict[str, Any]], metric: str) -> dict[int, float]:
    """The cell's metric by env step: evaluations as they are, training rows binned."""
    if metric == "success_rate":
        return success_by_step(rows)
    width = _bin_width(cell)
    bins: dict[int, list[float]] = defaultdict(list)
    for r in rows:
        if r.get("kind") == "train" and r.get(metric) is not None:
            bins[-(-int(r["env_steps"]) // width) * width].append(float(r[metric]))
    return {step: float(np.mean(v)) for step, v in bins.items()}


def collect_series(
    cells: list[Cell],
    metrics: tuple[str, ...] = tuple(METRICS),
    rows_of: dict[Path, Rows] | None = None,
) -> list[Series]:
    """Mean and std over seeds per (task, variant, sweep point, metric).

    Seeds are aligned on the steps they all reached, so a run still going shortens its
    group's curve rather than distorting the mean.
    """
    rows_of = read_rows(cells) if rows_of is None else rows_of
    groups: dict[tuple[str, str, str], list[Cell]] = defaultdict(list)
    for c in cells:
        if c.run_dir in rows_of:
            sweep = "" if c.sweep is None else f"{c.sweep[0]}={c.sweep[1]}"
            groups[(c.task, c.variant, sweep)].append(c)
    out = []
    for (task, variant, sweep), members in groups.items():
        for metric in metrics:
            per_seed = [(c.seed, _per_seed(c, rows_of[c.run_dir], metric)) for c in members]
            per_seed = [(s, p) for s, p in per_seed if p]
            if not per_seed:
                continue
            shared = sorted(set.intersection(*(set(p) for _, p in per_seed)))
            if not shared:
                continue
            values = np.array([[p[s] for s in shared] for _, p in per_seed])
            out.append(
                Series(
                    task,
                    variant,
                    sweep,
                    metric,
                    tuple(s for s, _ in per_seed),
                    np.array(shared),
                    values.mean(axis=0),
                    values.std(axis=0),
                )
            )
    return out


def write_csv(series: list[Series], path: Path, figure: str) -> Path:
    path.parent.mkdir(parents=True, exist_ok=True)
    with open(path, "w", newline="") as f:
        w = csv.writer(f)
        w.writerow(
            ["figure", "task", "variant", "sweep", "metric", "env_steps", "mean", "std", "seeds"]
        )
        for s in series:
            for step, m, sd in zip(s.env_steps, s.mean, s.std, strict=True):
                w.writerow(
                    [
                        figure,
                        s.task,
                        s.variant,
                        s.sweep,
                        s.metric,
                        int(step),
                        f"{m:.6g}",
                        f"{sd:.6g}",
                        " ".join(map(str, s.seeds)),
                    ]
                )
    return path


def _steps_axis(ax: Any) -> None:
    """Env steps in thousands, so that long runs keep readable ticks."""
    from matplotlib.ticker import FuncFormatter

    ax.set_xlabel("env steps")
    ax.xaxis.set_major_formatter(FuncFormatter(lambda x, _pos: f"{x / 1000:g}k"))


def _draw(ax: Any, s: Series, label: str | None = None, dashed: bool = False) -> None:
    color = variants()[s.variant].color
    n = len(s.seeds)
    (line,) = ax.plot(
        s.env_steps,
        s.mean,
        ls="--" if dashed else "-",
        color=color,
        marker="o",
        ms=2.5,
        label=label or f"{s.variant} ({n} seed{'s' if n > 1 else ''})",
    )
    ax.fill_between(s.env_steps, s.mean - s.std, s.mean + s.std, color=line.get_color(), alpha=0.18)


def figure1(series: list[Series], out: Path) -> Path | None:
    """Rows: tasks; columns: success rate, BC loss, filter fraction."""
    main = main_variants()
    chosen = [s for s in series if s.variant in main and not s.sweep]
    tasks = sorted({s.task for s in chosen})
    if not tasks:
        return None
    plt = pyplot()
    fig, axes = plt.subplots(len(tasks), 3, figsize=(14, 3.4 * len(tasks)), squeeze=False)
    for row, task in zip(axes, tasks, strict=True):
        for ax, metric in zip(row, METRICS, strict=True):
            for variant in main:
                for s in chosen:
                    if s.task == task and s.metric == metric and s.variant == variant:
                        _draw(ax, s)
            ax.set_title(f"{task}: {METRICS[metric]}", fontsize=10)
            _steps_axis(ax)
            ax.grid(alpha=0.3)
            if metric != "bc_loss":
                ax.set_ylim(-0.02, 1.02)
            if ax.lines:
                ax.legend(fontsize=8, loc="best")
    return save_figure(plt, fig, out)


def figure2(series: list[Series], out: Path) -> Path | None:
    """Rows: tasks; one success-rate panel per ablation present, beside its counterpart
    and, where the grid ran one, the unguided method."""
    counterpart = ablation_of()
    unguided = unguided_variants()
    present = sorted({s.variant for s in series if s.variant in counterpart and not s.sweep})
    tasks = sorted({s.task for s in series if s.variant in present})
    if not present:
        return None
    plt = pyplot()
    fig, axes = plt.subplots(
        len(tasks), len(present), figsize=(5.5 * len(present), 3.4 * len(tasks)), squeeze=False
    )
    for row, task in zip(axes, tasks, strict=True):
        for ax, ablation in zip(row, present, strict=True):
            drawn = [*((v, False) for v in unguided), (counterpart[ablation], False)]
            for variant, dashed in [*drawn, (ablation, True)]:
                for s in series:
                    if (s.task, s.variant, s.metric, s.sweep) == (
                        task,
                        variant,
                        "success_rate",
                        "",
                    ):
                        _draw(ax, s, dashed=dashed)
            ax.set_title(f"{task}: {ablation} vs {counterpart[ablation]}", fontsize=10)
            _steps_axis(ax)
            ax.set_ylabel("test success rate")
            ax.set_ylim(-0.02, 1.02)
            ax.grid(alpha=0.3)
            if ax.lines:
                ax.legend(fontsize=8, loc="best")
    return save_figure(plt, fig, out)


def render(spec: GridSpec, cells: list[Cell], out: Path) -> list[str]:
    """Write every figure the grid's runs support; return lines summarising them."""
    lines = []
    rows_of = read_rows(cells)  # every figure and table below reads from these
    series = collect_series(cells, rows_of=rows_of)
    figures = out / "figures"
    main = [s for s in series if s.variant in main_variants() and not s.sweep]
    if (png := figure1(series, figures / "figure1.png")) is not None:
        csv_path = write_csv(main, figures / "figure1.csv", "1")
        lines.append(f"figure 1: {png} ({csv_path})")
    counterpart = ablation_of()
    in_figure2 = {*counterpart, *counterpart.values(), *unguided_variants()}
    ablations = [
        s for s in series if not s.sweep and s.metric == "success_rate" and s.variant in in_figure2
    ]
    if (png := figure2(series, figures / "figure2.png")) is not None:
        csv_path = write_csv(ablations, figures / "figure2.csv", "2")
        lines.append(f"figure 2: {png} ({csv_path})")
    if (tables := write_seed_tables(cells, figures / "seeds.md", rows_of)) is not None:
        lines.append(f"per-seed tables: {tables}")
    if spec.sweep_key is not None:
        lines += render_sweep(spec, cells, rows_of, out)
    for s in sorted(series, key=lambda s: (s.task, s.sweep, s.variant)):
        if s.metric == "success_rate" and len(s.env_steps):
            swept = f" {s.sweep}" if s.sweep else ""
            lines.append(
                f"{s.task} {s.variant}{swept}: {len(s.seeds)} seed(s), success "
                f"{s.mean[-1]:.2f} +- {s.std[-1]:.2f} at {int(s.env_steps[-1])} env "
                "steps"
            )
    if not series:
        lines.append("no run has written metrics yet; nothing to plot")
    return lines
