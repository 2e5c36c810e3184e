"""A 2-D slice of a level-set RoA estimate, with trajectories of the guide from a grid."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from supervisor.estimate import LevelSetEstimate
from supervisor.estimators.model_report import LevelSetReport, LookaheadReport
from supervisor.lyapunov import ModelProblem
from supervisor.predicted import PredictedLevelSet

SLICE = (0, 1)
"""The plotted coordinates of the error state (cart-pole: cart to goal, pole angle); the
others are 0 at the start of every trajectory."""


def plot_roa_slice(
    problem: ModelProblem,
    estimate: LevelSetEstimate,
    report: LevelSetReport,
    out: Path,
    grid: int = 13,
    steps: int = 200,
    takeovers: np.ndarray | None = None,
    predicted: PredictedLevelSet | None = None,
    predicted_report: LookaheadReport | None = None,
) -> Path:
    """The slice at zero for the coordinates not plotted; ``takeovers`` (error states
    ``[K, n]`` where the guide took over in training) are drawn projected onto it; the
    boundary of the ``predicted`` (looked-ahead) estimate is drawn beside the level set's."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    i, j = SLICE
    n = len(problem.safe_bounds)
    half = problem.sample_box[[i, j]]
    u, w = np.meshgrid(np.linspace(-half[0], half[0], grid), np.linspace(-half[1], half[1], grid))
    paths, recovered = _guide_paths(problem, estimate, u.ravel(), w.ravel(), steps)

    fig, ax = plt.subplots(figsize=(6.4, 5.2))
    fu, fw = np.meshgrid(np.linspace(-half[0], half[0], 201), np.linspace(-half[1], half[1], 201))
    flat = np.zeros((fu.size, n))
    flat[:, i], flat[:, j] = fu.ravel(), fw.ravel()
    v = estimate.value(flat).reshape(fu.shape) / estimate.level
    levels, styles, names = [1.0], ["-"], ["estimate (V = c)"]
    takeover = report.takeover_margin
    if takeover is not None and predicted is None:  # the looked-ahead rule judges actions
        levels.insert(0, 1.0 - takeover)
        styles.insert(0, "--")
        names.insert(0, f"takeover (margin {takeover:.2f})")
    ax.contour(fu, fw, v, levels=levels, colors="k", linestyles=styles)
    if predicted is not None:
        cu, cw = np.meshgrid(np.linspace(-half[0], half[0], 81), np.linspace(-half[1], half[1], 81))
        coarse = np.zeros((cu.size, n))
        coarse[:, i], coarse[:, j] = cu.ravel(), cw.ravel()
        goals = np.zeros((cu.size, estimate.goal_to_state.shape[0]))
        m = predicted.margin(coarse, goals).reshape(cu.shape)
        ax.contour(cu, cw, m, levels=[0.0], colors="tab:purple", linestyles="-")
        ax.plot(
            [],
            [],
            color="tab:purple",
            label=f"looked ahead {predicted.horizon} guide steps (margin 0)",
        )
    for path, ok in zip(paths, recovered, strict=True):
        color = "tab:green" if ok else "tab:red"
        ax.plot(path[:, i], path[:, j], color=color, lw=0.5, alpha=0.4, zorder=1)
    for mask, color, name in (
        (recovered, "tab:green", "start: guide recovers"),
        (~recovered, "tab:red", "start: guide fails"),
    ):
        ax.scatter(
            u.ravel()[mask],
            w.ravel()[mask],
            s=16,
            c=color,
            edgecolors="k",
            linewidths=0.4,
            label=name,
            zorder=3,
        )
    if takeovers is not None and len(takeovers):
        label = f"takeovers in training ({len(takeovers)}, projected)"
        ax.scatter(
            takeovers[:, i],
            takeovers[:, j],
            s=14,
            marker="x",
            c="tab:blue",
            lw=0.8,
            zorder=4,
            label=label,
        )
    for name, style in zip(names, styles, strict=True):
        ax.plot([], [], "k" + style, label=name)
    ax.set_xlim(-half[0], half[0])
    ax.set_ylim(-half[1], half[1])
    ax.set_xlabel("cart to goal (m)")
    ax.set_ylabel("pole angle (rad)")
    title = f"RoA estimate, slice at zero rates; conservatism {report.conservatism:.2f}"
    if predicted_report is not None:
        title += f" (level set),\n{predicted_report.conservatism:.2f} (looked ahead)"
    ax.set_title(title, fontsize=10)
    ax.legend(loc="upper right", fontsize=8)
    ax.grid(alpha=0.3)
    fig.tight_layout()
    out.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(out, dpi=120)
    plt.close(fig)
    return out


def _guide_paths(
    problem: ModelProblem, estimate: LevelSetEstimate, u: np.ndarray, w: np.ndarray, steps: int
) -> tuple[np.ndarray, np.ndarray]:
    """The guide's paths on the model from starts ``(u, w)`` in the slice (the other
    coordinates 0), and whether each recovers."""
    i, j = SLICE
    starts = np.zeros((len(u), len(problem.safe_bounds)))
    starts[:, i], starts[:, j] = u, w
    paths = problem.simulate(starts, steps)
    unsafe = problem.unsafe(paths).any(axis=1)
    settled = np.abs(paths[:, -1]).max(axis=1) <= problem.settle_tolerance
    # Ending inside the certified (invariant, contracting) set counts as recovered too:
    # the guide is slow, and many of its paths are still settling when the plot stops.
    inside_at_end = estimate.value(paths[:, -1]) <= estimate.level
    return paths, (settled | inside_at_end) & ~unsafe
