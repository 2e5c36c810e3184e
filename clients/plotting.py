"""Learning curves from run directories, drawn like the paper's figures."""

from __future__ import annotations

from collections import defaultdict
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from agent.run_dir import RunDirectory, RunDirError


@dataclass(frozen=True)
class Curve:
    task: str
    method: str
    seeds: tuple[int, ...]
    env_steps: np.ndarray
    mean: np.ndarray
    std: np.ndarray


def load_eval_curves(run_dirs: list[Path]) -> list[Curve]:
    """Success rate against env steps, one curve per (task, method), mean and std over seeds.

    Seeds are aligned on the evaluation steps they all reached, so a run still going
    shortens its group's curve rather than distorting its mean.
    """
    groups: dict[tuple[str, str], list[tuple[int, dict[int, float]]]] = defaultdict(list)
    for path in run_dirs:
        run = RunDirectory.open(path)
        cfg = run.load_config()
        points = {
            int(r["env_steps"]): float(r["success_rate"])
            for r in run.read_metrics()
            if r.get("kind") == "eval" and r.get("success_rate") is not None
        }
        if not points:
            raise RunDirError(f"run '{path}' has no evaluation yet")
        groups[(cfg.task, cfg.method)].append((cfg.seed, points))
    curves = []
    for (task, method), runs in sorted(groups.items()):
        shared = sorted(set.intersection(*(set(points) for _, points in runs)))
        values = np.array([[points[s] for s in shared] for _, points in runs])
        curves.append(
            Curve(
                task=task,
                method=method,
                seeds=tuple(seed for seed, _ in runs),
                env_steps=np.array(shared),
                mean=values.mean(axis=0),
                std=values.std(axis=0),
            )
        )
    return curves


def plot_success(curves: list[Curve], out: Path) -> Path:
    """One panel per task; methods overlaid, mean +- 1 std over seeds shaded."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    tasks = sorted({c.task for c in curves})
    fig, axes = plt.subplots(1, len(tasks), figsize=(5 * len(tasks), 3.6), squeeze=False)
    for ax, task in zip(axes[0], tasks, strict=True):
        for curve in (c for c in curves if c.task == task):
            label = f"{curve.method} ({len(curve.seeds)} seed{'s' if len(curve.seeds) > 1 else ''})"
            (line,) = ax.plot(curve.env_steps, curve.mean, marker="o", ms=3, label=label)
            ax.fill_between(
                curve.env_steps,
                curve.mean - curve.std,
                curve.mean + curve.std,
                color=line.get_color(),
                alpha=0.2,
            )
        ax.set_title(task)
        ax.set_xlabel("env steps")
        ax.set_ylabel("test success rate")
        ax.set_ylim(-0.02, 1.02)
        ax.grid(alpha=0.3)
        ax.legend(loc="best")
    fig.tight_layout()
    out.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(out, dpi=120)
    plt.close(fig)
    return out


def plot_safety(run_dirs: list[Path], out: Path) -> Path:
    """Beside the test success rate: the supervisor's takeover fraction per training round
    and the training episodes that entered the unsafe set so far, one line per run."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, 3, figsize=(14, 3.6))
    runs = [RunDirectory.open(path) for path in run_dirs]
    several_seeds = len({run.load_config().seed for run in runs}) > 1
    for run in runs:
        cfg = run.load_config()
        label = f"{cfg.method}, supervisor {'on' if cfg.supervisor.enabled else 'off'}"
        if several_seeds:
            label += f", seed {cfg.seed}"
        metrics = run.read_metrics()
        evals = [
            r for r in metrics if r.get("kind") == "eval" and r.get("success_rate") is not None
        ]
        train = [r for r in metrics if r.get("kind") == "train" and "takeover_fraction" in r]
        axes[0].plot(
            [r["env_steps"] for r in evals],
            [r["success_rate"] for r in evals],
            marker="o",
            ms=3,
            label=label,
        )
        steps = [r["env_steps"] for r in train]
        axes[1].plot(steps, [r["takeover_fraction"] for r in train], label=label)
        axes[2].plot(steps, np.cumsum([r["safety_violations"] for r in train]), label=label)
    for ax, name in zip(
        axes,
        ("test success rate", "takeover fraction (training)", "unsafe training episodes"),
        strict=True,
    ):
        ax.set_xlabel("env steps")
        ax.set_ylabel(name)
        ax.grid(alpha=0.3)
    axes[0].set_ylim(-0.02, 1.02)
    axes[1].set_ylim(-0.02, 1.02)
    axes[0].legend(loc="best", fontsize=8)
    fig.tight_layout()
    out.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(out, dpi=120)
    plt.close(fig)
    return out
