"""The proficiency sweep of an experiment grid: each variant's final success rate and mean
filter fraction against the swept guide setting, beside the guide's own success rate."""

from __future__ import annotations

import csv
from collections import defaultdict
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from clients.figure_png import pyplot, save_figure
from clients.seed_tables import Rows, read_rows, success_by_step
from service.runs.experiment import Cell, GridSpec, guide_success_by_point, variants


@dataclass(frozen=True)
class SweepPoint:
    task: str
    variant: str
    value: Any
    seeds: tuple[int, ...]
    final_success: float
    final_success_std: float
    filter_fraction: float | None
    """The mean filter fraction over the run's training rounds."""
    late_filter_fraction: float | None
    """The mean over the last quarter of the run: how much it still imitates."""


def sweep_points(cells: list[Cell], rows_of: dict[Path, Rows] | None = None) -> list[SweepPoint]:
    rows_of = read_rows(cells) if rows_of is None else rows_of
    groups: dict[tuple[str, str, Any], list[Cell]] = defaultdict(list)
    for c in cells:
        if c.sweep is not None and c.run_dir in rows_of:
            groups[(c.task, c.variant, c.sweep[1])].append(c)
    points = []
    for (task, variant, _), members in groups.items():
        finals, fractions, late = [], [], []
        for c in members:
            rows = rows_of[c.run_dir]
            success = success_by_step(rows)
            if not success:
                continue
            finals.append(success[max(success)])  # at the run's last evaluation
            ff = [
                (int(r["env_steps"]), float(r["qfilter_fraction"]))
                for r in rows
                if r.get("kind") == "train" and r.get("qfilter_fraction") is not None
            ]
            if ff:
                fractions.append(float(np.mean([v for _, v in ff])))
                cut = 0.75 * c.cfg.steps
                late.append(float(np.mean([v for s, v in ff if s >= cut] or [ff[-1][1]])))
        if not finals:
            continue
        assert members[0].sweep is not None
        points.append(
            SweepPoint(
                task,
                variant,
                members[0].sweep[1],
                tuple(c.seed for c in members),
                float(np.mean(finals)),
                float(np.std(finals)),
                float(np.mean(fractions)) if fractions else None,
                float(np.mean(late)) if late else None,
            )
        )
    return sorted(points, key=lambda p: (p.task, p.variant, float(p.value)))


def _write_sweep_csv(
    points: list[SweepPoint],
    guide_success: dict[tuple[str, Any], float],
    key: str,
    out_csv: Path,
) -> None:
    """The numbers behind the sweep figure, one row per task, variant and swept value."""
    out_csv.parent.mkdir(parents=True, exist_ok=True)
    with open(out_csv, "w", newline="") as f:
        w = csv.writer(f)
        w.writerow(
            [
                "task",
                "variant",
                key,
                "seeds",
                "final_success_mean",
                "final_success_std",
                "filter_fraction_mean",
                "late_filter_fraction_mean",
                "guide_success",
            ]
        )
        for p in points:
            w.writerow(
                [
                    p.task,
                    p.variant,
                    p.value,
                    " ".join(map(str, p.seeds)),
                    f"{p.final_success:.4g}",
                    f"{p.final_success_std:.4g}",
                    "" if p.filter_fraction is None else f"{p.filter_fraction:.4g}",
                    "" if p.late_filter_fraction is None else f"{p.late_filter_fraction:.4g}",
                    guide_success.get((p.task, p.value), ""),
                ]
            )


def write_sweep(
    points: list[SweepPoint],
    guide_success: dict[tuple[str, Any], float],
    key: str,
    out_png: Path,
    out_csv: Path,
) -> tuple[Path, Path]:
    """Final success and filter fraction against the swept setting, one panel per task."""
    _write_sweep_csv(points, guide_success, key, out_csv)
    plt = pyplot()
    tasks = sorted({p.task for p in points})
    fig, axes = plt.subplots(len(tasks), 2, figsize=(11, 3.6 * len(tasks)), squeeze=False)
    for (ax_s, ax_f), task in zip(axes, tasks, strict=True):
        task_variants = sorted({p.variant for p in points if p.task == task})
        for variant in task_variants:
            mine = [p for p in points if p.task == task and p.variant == variant]
            xs = [float(p.value) for p in mine]
            color = variants()[variant].color
            ax_s.errorbar(
                xs,
                [p.final_success for p in mine],
                [p.final_success_std for p in mine],
                marker="o",
                capsize=3,
                color=color,
                label=variant,
            )
            if any(p.filter_fraction is not None for p in mine):
                ax_f.plot(
                    xs,
                    [p.filter_fraction for p in mine],
                    marker="o",
                    color=color,
                    label=f"{variant}: whole run",
                )
                ax_f.plot(
                    xs,
                    [p.late_filter_fraction for p in mine],
                    marker="s",
                    ls="--",
                    color=color,
                    label=f"{variant}: last quarter",
                )
        guide = sorted((float(v), g) for (t, v), g in guide_success.items() if t == task)
        if guide:
            ax_s.plot(
                [v for v, _ in guide],
                [g for _, g in guide],
                "k:",
                marker="x",
                label="the guide itself",
            )
        for ax, title in ((ax_s, "final test success"), (ax_f, "filter fraction")):
            ax.set_title(f"{task}: {title}", fontsize=10)
            ax.set_xlabel(key)
            ax.set_ylim(-0.02, 1.02)
            ax.grid(alpha=0.3)
            if ax.lines:
                ax.legend(fontsize=8, loc="best")
    return save_figure(plt, fig, out_png), out_csv


def render_sweep(
    spec: GridSpec, cells: list[Cell], rows_of: dict[Path, Rows], out: Path
) -> list[str]:
    """Write `OUT/figures/sweep.png` and `.csv`; return lines summarising each point."""
    assert spec.sweep_key is not None
    points = sweep_points(cells, rows_of)
    if not points:
        return []
    figures = out / "figures"
    guide = guide_success_by_point(cells, out, cells[0].cfg.schedule.test_set_size)
    png, csv_path = write_sweep(
        points, guide, spec.sweep_key, figures / "sweep.png", figures / "sweep.csv"
    )
    lines = [f"sweep: {png} ({csv_path})"]
    for p in points:
        ff = (
            ""
            if p.filter_fraction is None
            else (
                f", filter fraction {p.filter_fraction:.2f} (last quarter "
                f"{p.late_filter_fraction:.2f})"
            )
        )
        g = guide.get((p.task, p.value))
        lines.append(
            f"  {p.task} {p.variant} {spec.sweep_key}={p.value}"
            + ("" if g is None else f" (guide {g:.2f})")
            + f": final success {p.final_success:.2f} +- "
            f"{p.final_success_std:.2f}{ff}"
        )
    return lines
