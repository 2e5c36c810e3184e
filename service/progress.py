"""A job's progress, read from the metrics its training process writes, and the phase
it is in, from the record it keeps of it (``PhaseRecord``).

The training process appends to ``metrics.jsonl`` while the service reads it, so a
reader here keeps only complete lines: the last one may be half written. A resumed run
first cuts the file back to its checkpoint and then writes the same rows again, so row
``n`` (counted from 1) means the same row before and after a resume.

Before its first round a job spends minutes on steps that write no metrics (Q^G's guide
rollouts, fit and measurement; the supervisor's RoA calibration): its process reports
each as a phase (``agent.progress``) to a small JSON file, replaced whole a few times a
second (``PhaseFile``), which the service reads with ``read_phase``.
"""

from __future__ import annotations

import contextlib
import io
import json
import os
import threading
import time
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
    phase: str | None = None
    """The step its process is in (``agent.progress``): ``guide rollouts``, ``fitting
    Q^G``, ``measuring Q^G``, ``RoA calibration``, ``RoA fit``, ``training``; None before
    its process first reported one."""
    phase_done: int | None = None
    """How far the phase is, in its own unit (env steps, gradient steps, episodes)."""
    phase_total: int | None = None
    """Where the phase ends, in the same unit; None when not known ahead."""
    phase_rate: float | None = None
    """``phase_done`` per second since the phase began."""
    phase_eta_seconds: float | None = None
    success_rate_unsupervised: float | None = None
    """The unsupervised policy's success in the same evaluation as ``success_rate``, where that one
    was supervised (the deployed system); None otherwise."""

    def to_json(self) -> dict[str, Any]:
        return asdict(self)


def progress_of(
    rows: list[dict[str, Any]],
    total_steps: int,
    live_workers: int,
    phase: PhaseRecord | None = None,
) -> Progress:
    train = [r for r in rows if r.get("kind") == "train"]
    evals = [r for r in rows if r.get("kind") == "eval" and r.get("success_rate") is not None]
    last = train[-1] if train else {}
    done = int(last.get("env_steps", 0))
    wall = float(last.get("wall_time", 0.0) or 0.0)
    rate = done / wall if done and wall > 0 else None
    remaining = max(total_steps - done, 0)
    eta = remaining / rate if rate else None
    optional: dict[str, Any] = {
        k: (float(last[k]) if last.get(k) is not None else None) for k in OPTIONAL_KEYS
    }
    return Progress(
        env_steps=done,
        total_steps=total_steps,
        fraction=min(done / total_steps, 1.0) if total_steps else 0.0,
        steps_per_second=None if rate is None else round(rate, 2),
        eta_seconds=None if eta is None else round(eta, 1),
        success_rate=float(evals[-1]["success_rate"]) if evals else None,
        success_rate_at=int(evals[-1]["env_steps"]) if evals else None,
        live_workers=live_workers,
        success_rate_unsupervised=_unsupervised_success(evals[-1]) if evals else None,
        **optional,
        **({} if phase is None else phase.progress_fields()),
    )


@dataclass(frozen=True)
class PhaseRecord:
    """The phase a job process is in, as it last wrote it."""

    phase: str
    done: int
    total: int | None
    started_at: float
    """Wall time (``time.time``) when the process began the phase."""
    updated_at: float
    """When it wrote this record."""

    def rate(self) -> float | None:
        elapsed = self.updated_at - self.started_at
        return self.done / elapsed if self.done and elapsed > 0 else None

    def progress_fields(self) -> dict[str, Any]:
        """The ``phase*`` fields of ``Progress``."""
        rate = self.rate()
        left = None if self.total is None else max(self.total - self.done, 0)
        eta = left / rate if rate and left is not None else None
        return {
            "phase": self.phase,
            "phase_done": self.done,
            "phase_total": self.total,
            "phase_rate": None if rate is None else round(rate, 2),
            "phase_eta_seconds": None if eta is None else round(eta, 1),
        }

    @classmethod
    def from_json(cls, data: Any) -> PhaseRecord | None:
        """The record, or None for anything that is not one (a file of another version)."""
        if not isinstance(data, dict):
            return None
        try:
            total = data["total"]
            return cls(
                phase=str(data["phase"]),
                done=int(data["done"]),
                total=None if total is None else int(total),
                started_at=float(data["started_at"]),
                updated_at=float(data["updated_at"]),
            )
        except (KeyError, TypeError, ValueError):
            return None


def read_phase(path: Path) -> PhaseRecord | None:
    """The phase recorded at ``path``; None when there is none (or it cannot be read)."""
    try:
        return PhaseRecord.from_json(json.loads(path.read_bytes()))
    except (OSError, ValueError):
        return None


class PhaseFile:
    """A ``ProgressFn`` (``agent.progress``) that keeps the latest phase at ``path``,
    replaced whole so that a reader never sees half a record. Wrap it in
    ``agent.progress.throttled``: each call writes a file."""

    def __init__(self, path: Path, clock: Any = time.time) -> None:
        self.path = path
        self._clock = clock
        self._phase: str | None = None
        self._started_at = 0.0

    def __call__(self, phase: str, done: int, total: int | None) -> None:
        now = self._clock()
        if phase != self._phase:
            self._phase, self._started_at = phase, now
        record = {
            "phase": phase,
            "done": done,
            "total": total,
            "started_at": self._started_at,
            "updated_at": now,
        }
        tmp = self.path.with_name(f".{self.path.name}.{os.getpid()}.tmp")
        # A full disk must not end the training it reports on.
        with contextlib.suppress(OSError):
            self.path.parent.mkdir(parents=True, exist_ok=True)
            tmp.write_text(json.dumps(record))
            os.replace(tmp, self.path)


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


def _unsupervised_success(row: dict[str, Any]) -> float | None:
    value = row.get("success_rate_unsupervised")
    return None if value is None else float(value)
