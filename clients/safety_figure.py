"""Safe training at a glance: per task, supervisor on against off, mean +- 1 std over seeds.

Runs are grouped by (task, method, supervisor on or off) and their seeds aligned on the
env steps they all reached, as ``clients.plotting.load_eval_curves`` groups the success
curves. Each task gets one figure of three panels against env steps: test success (the
evaluation as the run had it, and for supervised runs the policy alone, dashed), the
unsafe training episodes so far (cumulative), and the takeover fraction of each training
round; beside it, a CSV of every number drawn, and of the training episodes that succeeded
so far (cumulative), from which the summary gives Recovery RL's measure: training successes
per unsafe training episode, and the supervised run's as a multiple of the unsupervised run's.
"""

from __future__ import annotations

import csv
from collections import defaultdict
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from agent.run_dir import RunDirectory, RunDirError

METRICS = {
    "success_rate": "test success rate",
    "success_rate_unsupervised": "test success rate",
    "violations": "unsafe training episodes (cumulative)",
    "takeover_fraction": "takeover fraction (training)",
    "successes": "successful training episodes (cumulative)",
}
"""What each curve is, by its CSV name; the policy alone shares the success panel, and the
training successes are in the CSV and the summary only."""
PANELS = ("success_rate", "violations", "takeover_fraction")


@dataclass(frozen=True)
class SafetyCurve:
    task: str
    method: str
    supervised: bool
    metric: str
    seeds: tuple[int, ...]
    env_steps: np.ndarray
    mean: np.ndarray
    std: np.ndarray

    @property
    def group(self) -> str:
        return f"{self.method}, supervisor {'on' if self.supervised else 'off'}"


def expand_run_dirs(paths: list[Path]) -> list[Path]:
    """Run directories as given, and for a folder that is none, every run directory
    below it (an experiment's grid, a folder of seeds)."""
    runs: list[Path] = []
    for path in paths:
        if (path / "config.json").is_file() or not path.is_dir():
            runs.append(path)  # RunDirectory.open says what is wrong with a bad one
            continue
        found = sorted(p.parent for p in path.rglob("config.json"))
        # A run's own folders are part of it, never runs of their own.
        below = [p for p in found if not any(q in p.parents for q in found)]
        if not below:
            raise RunDirError(f"'{path}' is no run directory and holds none")
        runs.extend(below)
    return runs


def _series(rows: list[dict[str, Any]], kind: str, key: str) -> dict[int, float]:
    return {
        int(r["env_steps"]): float(r[key])
        for r in rows
        if r.get("kind") == kind and r.get(key) is not None
    }


def _running_total(train: list[dict[str, Any]], per_round: Sequence[float]) -> dict[int, float]:
    """Env steps of each training round -> the sum of ``per_round`` up to it."""
    counts = np.cumsum(per_round)
    return {int(r["env_steps"]): float(n) for r, n in zip(train, counts, strict=True)}


def _cumulative_violations(train: list[dict[str, Any]]) -> dict[int, float]:
    return _running_total(train, [int(r.get("safety_violations", 0)) for r in train])


def _cumulative_successes(train: list[dict[str, Any]]) -> dict[int, float]:
    """Successful training episodes so far: each round's success rate times its episodes
    (``episodes`` counts them cumulatively)."""
    before = [0] + [int(r["episodes"]) for r in train[:-1]]
    per_round = [
        round(float(r.get("train_success_rate") or 0.0) * (int(r["episodes"]) - done))
        for r, done in zip(train, before, strict=True)
    ]
    return _running_total(train, per_round)


def _per_seed(rows: list[dict[str, Any]]) -> dict[str, dict[int, float]]:
    train = [r for r in rows if r.get("kind") == "train"]
    return {
        "success_rate": _series(rows, "eval", "success_rate"),
        "success_rate_unsupervised": _series(rows, "eval", "success_rate_unsupervised"),
        "violations": _cumulative_violations(train),
        "takeover_fraction": _series(rows, "train", "takeover_fraction"),
        "successes": _cumulative_successes(train),
    }


def load_safety_curves(run_dirs: list[Path]) -> list[SafetyCurve]:
    """Mean and std over seeds per (task, method, supervisor, metric); a metric no seed of
    a group has (the policy alone of unsupervised runs) gives no curve."""
    groups: dict[tuple[str, str, bool], list[tuple[int, dict[str, dict[int, float]]]]]
    groups = defaultdict(list)
    for path in expand_run_dirs(run_dirs):
        run = RunDirectory.open(path)
        cfg = run.load_config()
        series = _per_seed(run.read_metrics())
        if not series["success_rate"] and not series["violations"]:
            raise RunDirError(f"run '{path}' has no training round yet")
        groups[(cfg.task, cfg.method, cfg.supervisor.enabled)].append((cfg.seed, series))
    curves = []
    for (task, method, supervised), runs in sorted(groups.items()):
        for metric in METRICS:
            per_seed = [series[metric] for _, series in runs]
            if not all(per_seed):
                continue
            shared = sorted(set.intersection(*(set(points) for points in per_seed)))
            values = np.array([[points[s] for s in shared] for points in per_seed])
            seeds = tuple(seed for seed, _ in runs)
            mean, std = values.mean(axis=0), values.std(axis=0)
            curves.append(
                SafetyCurve(task, method, supervised, metric, seeds, np.array(shared), mean, std)
            )
    return curves


def figure_paths(tasks: list[str], out: Path) -> dict[str, Path]:
    """``out`` for a single task; ``STEM-TASK.SUFFIX`` beside it for each of several."""
    if len(tasks) == 1:
        return {tasks[0]: out}
    return {task: out.with_name(f"{out.stem}-{task}{out.suffix or '.png'}") for task in tasks}


def write_csv(curves: list[SafetyCurve], path: Path) -> Path:
    with path.open("w", newline="") as f:
        writer = csv.writer(f)
        writer.writerow(
            ["task", "method", "supervisor", "metric", "seeds", "env_steps", "mean", "std"]
        )
        for c in curves:
            for step, mean, std in zip(c.env_steps, c.mean, c.std, strict=True):
                writer.writerow(
                    [
                        c.task,
                        c.method,
                        "on" if c.supervised else "off",
                        c.metric,
                        len(c.seeds),
                        int(step),
                        repr(float(mean)),
                        repr(float(std)),
                    ]
                )
    return path


def plot_safety_by_task(curves: list[SafetyCurve], out: Path) -> list[Path]:
    """One figure per task (and its CSV beside it); returns the figures written."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    tasks = sorted({c.task for c in curves})
    written = []
    for task, path in figure_paths(tasks, out).items():
        mine = [c for c in curves if c.task == task]
        fig, axes = plt.subplots(1, len(PANELS), figsize=(15, 3.8))
        colours = {g: f"C{i}" for i, g in enumerate(sorted({c.group for c in mine}))}
        for c in mine:
            if c.metric == "successes":
                continue  # in the CSV and the summary
            panel = "success_rate" if c.metric == "success_rate_unsupervised" else c.metric
            ax = axes[PANELS.index(panel)]
            alone = c.metric == "success_rate_unsupervised"
            label = f"{c.group} ({len(c.seeds)} seed{'s' if len(c.seeds) > 1 else ''})"
            (line,) = ax.plot(
                c.env_steps,
                c.mean,
                ls="--" if alone else "-",
                marker="o",
                ms=3,
                color=colours[c.group],
                label=f"{c.group}: policy alone" if alone else label,
            )
            ax.fill_between(
                c.env_steps, c.mean - c.std, c.mean + c.std, color=line.get_color(), alpha=0.15
            )
        for ax, metric in zip(axes, PANELS, strict=True):
            ax.set_xlabel("env steps")
            ax.set_ylabel(METRICS[metric])
            ax.grid(alpha=0.3)
        axes[0].set_ylim(-0.02, 1.02)
        # Unsupervised counts run to thousands, supervised ones to tens: both must show.
        axes[1].set_yscale("symlog", linthresh=10)
        axes[2].set_ylim(-0.02, 1.02)
        axes[0].legend(loc="best", fontsize=8)
        fig.suptitle(f"{task}: supervisor on against off, mean +- 1 std over seeds")
        fig.tight_layout()
        path.parent.mkdir(parents=True, exist_ok=True)
        fig.savefig(path, dpi=120)
        plt.close(fig)
        write_csv(mine, path.with_suffix(".csv"))
        written.append(path)
    return written


GroupKey = tuple[str, str, bool]
"""(task, method, supervised)."""


def _by_group(curves: list[SafetyCurve]) -> dict[GroupKey, dict[str, SafetyCurve]]:
    found: dict[GroupKey, dict[str, SafetyCurve]] = defaultdict(dict)
    for c in curves:
        found[(c.task, c.method, c.supervised)][c.metric] = c
    return found


def successes_per_violation(curves: list[SafetyCurve]) -> dict[GroupKey, float]:
    """Recovery RL's measure per (task, method, supervised), at the last shared point: the
    seeds' training successes over their unsafe training episodes (inf when none was
    unsafe)."""
    ratios = {}
    for key, by_metric in _by_group(curves).items():
        if "successes" in by_metric and "violations" in by_metric:
            successes = by_metric["successes"].mean[-1]
            violations = by_metric["violations"].mean[-1]
            ratios[key] = float(successes / violations) if violations > 0 else float("inf")
    return ratios


def summary_lines(curves: list[SafetyCurve]) -> list[str]:
    """Per group, its last shared point: unsafe training episodes, training successes per
    unsafe one, and test success; then per (task, method) run both ways, the supervised
    run's successes per unsafe episode as a multiple of the unsupervised run's."""
    ratios = successes_per_violation(curves)
    lines = []
    for key, by_metric in _by_group(curves).items():
        parts = []
        if "violations" in by_metric:
            v = by_metric["violations"]
            parts.append(
                f"{v.mean[-1]:.1f} +- {v.std[-1]:.1f} unsafe training episodes by "
                f"{v.env_steps[-1]} env steps"
            )
            if ratios.get(key, float("inf")) != float("inf"):
                parts.append(f"{ratios[key]:.3g} training successes per unsafe episode")
        for metric, what in (
            ("success_rate", "test success"),
            ("success_rate_unsupervised", "policy alone"),
        ):
            if metric in by_metric:
                s = by_metric[metric]
                parts.append(f"{what} {s.mean[-1]:.2f} +- {s.std[-1]:.2f}")
        any_curve = next(iter(by_metric.values()))
        lines.append(
            f"{any_curve.task} {any_curve.group}: {len(any_curve.seeds)} seed(s), "
            + ", ".join(parts)
        )
    for (task, method, supervised), on in ratios.items():
        off = ratios.get((task, method, False))
        if not supervised or off is None or off == float("inf"):
            continue  # nothing to compare with, or nothing unsafe to cut
        if on == float("inf"):
            lines.append(f"{task} {method}: supervised, no training episode was unsafe")
        elif off > 0:
            lines.append(
                f"{task} {method}: the supervisor gives {on / off:.3g} times the "
                "training successes per unsafe episode of the unsupervised run"
            )
    return lines
