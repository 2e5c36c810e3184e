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
from pathlib import Path
from typing import Any, Protocol

log = logging.getLogger("shepherd.workers")
STATUS_FILE = Path("workers") / "status.json"


class ReportsWorkers(Protocol):
    def report(self) -> dict[str, Any]: ...

    def worker_pids(self) -> dict[str, int]: ...


def status_path(run_dir: Path) -> Path:
    return run_dir / STATUS_FILE


def workers_of(collector: ReportsWorkers, *, ended: bool = False) -> list[dict[str, Any]]:
    """Every worker the collector has heard of: live, lost, or done (``ended``)."""
    report = collector.report()
    try:
        pids = collector.worker_pids()
    except RuntimeError:
        # Its dispatcher replaced a local worker while we read: those pids next time.
        pids = {}
    live = set(report["live_workers"])
    lost: dict[str, str] = report["lost_workers"]
    episodes: dict[str, int] = report["episodes_by_worker"]
    ids = sorted(live | set(lost) | set(episodes))
    return [
        {
            "worker_id": wid,
            "live": wid in live and not ended,
            "episodes": int(episodes.get(wid, 0)),
            "pid": pids.get(wid),
            "lost": None if wid in live else lost.get(wid, "the job ended" if ended else None),
        }
        for wid in ids
    ]


def write_status(path: Path, workers: list[dict[str, Any]]) -> None:
    """Replace the file in one rename, so a reader never sees half of it."""
    path.parent.mkdir(parents=True, exist_ok=True)
    body = {"pid": os.getpid(), "updated_at": time.time(), "workers": workers}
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
        self._last: list[dict[str, Any]] | None = None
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
