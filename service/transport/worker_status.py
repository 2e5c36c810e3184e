"""A job process's simulator workers, published in its run directory for the service.

The job process owns the Zenoh session; the service does not talk Zenoh. So the job
process writes what its collector knows of its workers to ``RUN_DIR/workers/status.json``
whenever that changes (and at most every ``every_s``), atomically, and the service reads
the file. The file names the process that wrote it: a file left by an earlier process of
the job (killed, then resumed) says nothing about the workers of the one running now.
"""

from __future__ import annotations

import contextlib
import json
import logging
import os
import threading
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any, Protocol

log = logging.getLogger("shepherd.workers")
STATUS_FILE = Path("workers") / "status.json"


@dataclass(frozen=True)
class WorkerSummary:
    """What a collector knows of its workers: who is live, who was lost and why, who
    delivered what, and the frames it refused or did not need."""

    live_workers: list[str] = field(default_factory=list)
    lost_workers: dict[str, str] = field(default_factory=dict)
    """Every worker lost so far, with why."""
    untrusted_workers: list[str] = field(default_factory=list)
    """Workers lost by silence or exit: refused whatever they send."""
    episodes_by_worker: dict[str, int] = field(default_factory=dict)
    rejected: dict[str, int] = field(default_factory=dict)
    """Frames refused, by reason."""
    discarded: dict[str, int] = field(default_factory=dict)
    """Valid episodes not needed (a duplicate, or after their round ended), by why."""

    def describe(self) -> str:
        """The line ``shepherd train`` prints when a run on workers ends."""
        lost = "; ".join(f"{w} ({why})" for w, why in self.lost_workers.items()) or "none"
        rejected = sum(self.rejected.values())
        reasons = ", ".join(f"{k} {v}" for k, v in sorted(self.rejected.items()))
        return (
            f"workers: episodes {self.episodes_by_worker or 'none'}; lost: {lost}; "
            f"rejected frames: {rejected}" + (f" ({reasons})" if reasons else "")
        )

    def rows(self, pids: dict[str, int], *, ended: bool = False) -> list[WorkerRow]:
        """One row per worker heard of: live, lost, or done (``ended``)."""
        live = set(self.live_workers)
        lost, episodes = self.lost_workers, self.episodes_by_worker
        return [
            WorkerRow(
                worker_id=wid,
                live=wid in live and not ended,
                episodes=int(episodes.get(wid, 0)),
                pid=pids.get(wid),
                lost=None if wid in live else lost.get(wid, "the job ended" if ended else None),
            )
            for wid in sorted(live | set(lost) | set(episodes))
        ]

    def to_json(self) -> dict[str, Any]:
        return asdict(self)

    @classmethod
    def from_json(cls, body: dict[str, Any]) -> WorkerSummary:
        return cls(
            live_workers=list(body.get("live_workers", [])),
            lost_workers=dict(body.get("lost_workers", {})),
            untrusted_workers=list(body.get("untrusted_workers", [])),
            episodes_by_worker={k: int(v) for k, v in body.get("episodes_by_worker", {}).items()},
            rejected={k: int(v) for k, v in body.get("rejected", {}).items()},
            discarded={k: int(v) for k, v in body.get("discarded", {}).items()},
        )


@dataclass(frozen=True)
class WorkerRow:
    """One worker as ``status.json`` lists it (and the service shows it)."""

    worker_id: str
    live: bool
    episodes: int
    pid: int | None
    """Its process, for a worker the job process started on this machine."""
    lost: str | None
    """Why it was lost, or None while live."""

    def to_json(self) -> dict[str, Any]:
        return asdict(self)

    @classmethod
    def from_json(cls, body: dict[str, Any]) -> WorkerRow:
        return cls(
            worker_id=str(body["worker_id"]),
            live=bool(body["live"]),
            episodes=int(body["episodes"]),
            pid=None if body.get("pid") is None else int(body["pid"]),
            lost=None if body.get("lost") is None else str(body["lost"]),
        )


class ReportsWorkers(Protocol):
    def report(self) -> WorkerSummary: ...

    def worker_pids(self) -> dict[str, int]: ...


def status_path(run_dir: Path) -> Path:
    return run_dir / STATUS_FILE


def workers_of(collector: ReportsWorkers, *, ended: bool = False) -> list[WorkerRow]:
    """Every worker the collector has heard of: live, lost, or done (``ended``)."""
    summary = collector.report()
    try:
        pids = collector.worker_pids()
    except RuntimeError:
        # Its dispatcher replaced a local worker while we read: those pids next time.
        pids = {}
    return summary.rows(pids, ended=ended)


def write_status(path: Path, workers: list[WorkerRow]) -> None:
    """Replace the file in one rename, so a reader never sees half of it."""
    path.parent.mkdir(parents=True, exist_ok=True)
    rows = [w.to_json() for w in workers]
    body = {"pid": os.getpid(), "updated_at": time.time(), "workers": rows}
    tmp = path.with_name(f".{path.name}.{os.getpid()}.tmp")
    tmp.write_text(json.dumps(body))
    os.replace(tmp, path)


def read_status(path: Path, pid: int) -> list[dict[str, Any]]:
    """The workers of process ``pid`` as it last wrote them; none if it has not yet."""
    try:
        body = json.loads(path.read_text())
    except (FileNotFoundError, json.JSONDecodeError):
        return []
    if not isinstance(body, dict) or body.get("pid") != pid:
        return []
    workers = body.get("workers")
    return [w for w in workers if isinstance(w, dict)] if isinstance(workers, list) else []


class StatusPublisher:
    """A thread that writes the collector's workers whenever they change."""

    def __init__(self, collector: ReportsWorkers, path: Path, every_s: float = 0.5) -> None:
        self.collector = collector
        self.path = path
        self.every_s = every_s
        self._stop = threading.Event()
        self._last: list[WorkerRow] | None = None
        self._thread = threading.Thread(target=self._loop, daemon=True, name="worker-status")

    def start(self) -> StatusPublisher:
        self.publish()
        self._thread.start()
        return self

    def publish(self, *, ended: bool = False) -> None:
        workers = workers_of(self.collector, ended=ended)
        if workers != self._last:
            write_status(self.path, workers)
            self._last = workers

    def close(self) -> None:
        """Stop, and write the workers as done: the job's workers end with it."""
        self._stop.set()
        if self._thread.is_alive():
            self._thread.join(timeout=5)
        with contextlib.suppress(OSError):
            self.publish(ended=True)

    def _loop(self) -> None:
        while not self._stop.wait(self.every_s):
            try:
                self.publish()
            except OSError as exc:  # a full disk: the job trains on, the status waits
                log.warning("cannot write %s: %s", self.path, exc)
