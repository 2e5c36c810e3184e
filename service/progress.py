"""A job's progress, read from the metrics its training process writes.

The training process appends to ``metrics.jsonl`` while the service reads it, so a
reader here keeps only complete lines: the last one may be half written. A resumed run
first cuts the file back to its checkpoint and then writes the same rows again, so row
``n`` (counted from 1) means the same row before and after a resume.
"""

from __future__ import annotations

import io
import json
import threading
from collections import OrderedDict
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

OPTIONAL_KEYS = (
    "bc_loss",
    "qfilter_fraction",
    "takeover_fraction",
    "safety_violations",
    "safety_violations_total",
)
"""Train-row metrics reported when the run logs them: the guided methods log the first
two, a supervised run the last three."""


class MetricsReader:
    """Rows of ``metrics.jsonl`` files, parsed once per change of the file."""

    def __init__(self, capacity: int = 64) -> None:
        self._cache: OrderedDict[Path, tuple[tuple[int, int], list[dict[str, Any]]]] = OrderedDict()
        self._lock = threading.Lock()
        self._capacity = capacity

    def rows(self, path: Path) -> list[dict[str, Any]]:
        try:
            st = path.stat()
        except FileNotFoundError:
            return []
        key = (st.st_mtime_ns, st.st_size)
        with self._lock:
            hit = self._cache.get(path)
            if hit is not None and hit[0] == key:
                self._cache.move_to_end(path)
                return hit[1]
        rows = read_complete_rows(path)
        with self._lock:
            self._cache[path] = (key, rows)
            self._cache.move_to_end(path)
            while len(self._cache) > self._capacity:
                self._cache.popitem(last=False)
        return rows


def read_complete_rows(path: Path) -> list[dict[str, Any]]:
    try:
        data = path.read_bytes()
    except FileNotFoundError:
        return []
    rows = []
    for line in io.BytesIO(data):
        if not line.endswith(b"\n"):
            break  # being written now
        try:
            row = json.loads(line)
        except json.JSONDecodeError:
            continue  # a line torn by a kill; the resume that follows drops it
        if isinstance(row, dict):
            rows.append(row)
    return rows


@dataclass(frozen=True)
class Progress:
    env_steps: int
    total_steps: int
    fraction: float
    steps_per_second: float | None
    """Env steps per second of the run's own wall time, evaluations included."""
    eta_seconds: float | None
    success_rate: float | None
    success_rate_at: int | None
    """The env steps of the evaluation that gave ``success_rate``."""
    bc_loss: float | None
    qfilter_fraction: float | None
    takeover_fraction: float | None
    safety_violations: float | None
    """In the last round; ``safety_violations_total`` counts them over the run."""
    safety_violations_total: float | None
    live_workers: int
    """What collects the job's episodes now: its live simulator workers (local and remote),
    or 1 for a running job that collects in its own process; 0 when it is not running."""

    def to_json(self) -> dict[str, Any]:
        return asdict(self)


def progress_of(rows: list[dict[str, Any]], total_steps: int, live_workers: int) -> Progress:
    train = [r for r in rows if r.get("kind") == "train"]
    evals = [r for r in rows if r.get("kind") == "eval" and r.get("success_rate") is not None]
    last = train[-1] if train else {}
    done = int(last.get("env_steps", 0))
    wall = float(last.get("wall_time", 0.0) or 0.0)
    rate = done / wall if done and wall > 0 else None
    remaining = max(total_steps - done, 0)
    eta = remaining / rate if rate else None
    optional = {k: (float(last[k]) if last.get(k) is not None else None) for k in OPTIONAL_KEYS}
    return Progress(
        env_steps=done,
        total_steps=total_steps,
        fraction=min(done / total_steps, 1.0) if total_steps else 0.0,
        steps_per_second=None if rate is None else round(rate, 2),
        eta_seconds=None if eta is None else round(eta, 1),
        success_rate=float(evals[-1]["success_rate"]) if evals else None,
        success_rate_at=int(evals[-1]["env_steps"]) if evals else None,
        live_workers=live_workers,
        **optional,
    )


def page_rows(
    rows: list[dict[str, Any]], after_step: int, limit: int, kind: str | None
) -> tuple[list[dict[str, Any]], int | None]:
    """Rows with ``env_steps > after_step`` (of one kind, if given), at most ``limit``;
    and the ``after_step`` of the next page (None when this is the last one so far)."""
    chosen = [
        r
        for r in rows
        if int(r.get("env_steps", 0)) > after_step and (kind is None or r.get("kind") == kind)
    ]
    page = chosen[:limit]
    if len(chosen) <= limit or not page:
        return page, None
    # Rows of both kinds share a step (a round and its evaluation): never split a step.
    last_step = int(page[-1]["env_steps"])
    page = [r for r in chosen if int(r["env_steps"]) <= last_step]
    return page, last_step


def render_plot(rows: list[dict[str, Any]], title: str) -> bytes:
    """PNG: test success rate against env steps, and BC loss and filter fraction where
    the run logs them (the panels of the paper's Figure 1)."""
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    evals = [r for r in rows if r.get("kind") == "eval" and r.get("success_rate") is not None]
    train = [r for r in rows if r.get("kind") == "train"]
    panels: list[tuple[str, list[int], list[float]]] = [
        (
            "test success rate",
            [int(r["env_steps"]) for r in evals],
            [float(r["success_rate"]) for r in evals],
        )
    ]
    for key in ("bc_loss", "qfilter_fraction", "takeover_fraction"):
        points = [(int(r["env_steps"]), float(r[key])) for r in train if r.get(key) is not None]
        if points:
            panels.append((key.replace("_", " "), [p[0] for p in points], [p[1] for p in points]))
    # A Figure without pyplot: pyplot's global state is not safe across request threads.
    fig = Figure(figsize=(4.5 * len(panels), 3.4))
    FigureCanvasAgg(fig)
    for i, (label, x, y) in enumerate(panels):
        ax = fig.add_subplot(1, len(panels), i + 1)
        ax.plot(x, y, marker="o", ms=3)
        ax.set_xlabel("env steps")
        ax.set_ylabel(label)
        if label == "test success rate":
            ax.set_ylim(-0.02, 1.02)
        ax.grid(alpha=0.3)
    fig.suptitle(title)
    fig.tight_layout()
    out = io.BytesIO()
    fig.savefig(out, format="png", dpi=110)
    return out.getvalue()
