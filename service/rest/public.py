"""A stored job as the API shows it, and the reads every job route shares: the job or a
404, and its run's metrics rows.

A job's JSON is made once per change of what it shows (``JobViews``): a page of live jobs
asks for each every two seconds, and most of those asks find nothing new. What it shows
changes with its row in the store (status, reason, attempts, times, pid), its metrics
file and its workers' status file (both by size and mtime), its live workers, and
whether it has a checkpoint.
"""

from __future__ import annotations

import threading
from collections import OrderedDict
from pathlib import Path
from typing import Any

from fastapi import Request

from agent.config import TrainConfig
from service.progress import MetricsReader, progress_of
from service.rest.errors import Problem
from service.rest.models import JobPublic
from service.runner import JobRunner, progress_file_of, run_dir_of
from service.store import Job, JobStore
from service.transport.worker_status import status_path


def metrics_rows(request: Request, job_id: str) -> list[dict[str, Any]]:
    """The job's metrics rows so far, through the app's reader (it parses a file once per
    change)."""
    reader: MetricsReader = request.app.state.reader
    return reader.rows(run_dir_of(request.app.state.settings.runs_root, job_id) / "metrics.jsonl")


def _file_key(path: Path) -> tuple[int, int] | None:
    try:
        st = path.stat()
    except FileNotFoundError:
        return None
    return st.st_mtime_ns, st.st_size


class JobViews:
    """Each job as the API shows it (``JobPublic``, as JSON), made again only when it
    changes; its validated spec, which never changes, kept apart."""

    def __init__(self, runs_root: Path, runner: JobRunner, reader: MetricsReader) -> None:
        self.runs_root, self.runner, self.reader = runs_root, runner, reader
        self._views: OrderedDict[str, tuple[tuple[Any, ...], JobPublic, bytes]] = OrderedDict()
        self._specs: OrderedDict[tuple[str, float], TrainConfig] = OrderedDict()
        self._paths: dict[str, tuple[Path, Path, Path, Path]] = {}
        self._lock = threading.Lock()
        self.capacity = 512

    def _files(self, job_id: str) -> tuple[Path, Path, Path, Path]:
        """The job's metrics file, its workers' status file, its phase file and its
        checkpoint."""
        files = self._paths.get(job_id)
        if files is None:
            run_dir = run_dir_of(self.runs_root, job_id)
            phase = progress_file_of(self.runs_root, job_id)
            files = self._paths[job_id] = (
                run_dir / "metrics.jsonl",
                status_path(run_dir),
                phase,
                run_dir / "checkpoint.pt",
            )
        return files

    def _key(self, job: Job) -> tuple[Any, ...]:
        metrics, workers_status, phase, checkpoint = self._files(job.id)
        # A job without workers: whether its process runs (no I/O). With workers: their
        # status file, read again only when it changes.
        workers = (
            self.runner.live_workers(job.id) if job.workers == 0 else _file_key(workers_status)
        )
        return (
            job.status,
            job.reason,
            job.pid,
            job.attempts,
            job.started_at,
            job.finished_at,
            job.workers,
            job.node,
            _file_key(metrics),
            workers,
            _file_key(phase),
            checkpoint.exists(),
        )

    def _spec(self, job: Job) -> TrainConfig:
        key = (job.id, job.created_at)
        with self._lock:
            spec = self._specs.get(key)
        if spec is None:
            spec = TrainConfig.model_validate(job.spec)
            with self._lock:
                self._specs[key] = spec
                while len(self._specs) > self.capacity:
                    self._specs.popitem(last=False)
        return spec

    def view(self, job: Job) -> tuple[JobPublic, bytes]:
        """The job as shown, and as JSON."""
        key = self._key(job)
        with self._lock:
            hit = self._views.get(job.id)
            if hit is not None and hit[0] == key:
                self._views.move_to_end(job.id)
                return hit[1], hit[2]
        rows = self.reader.rows(self._files(job.id)[0])
        shown = JobPublic(
            id=job.id,
            status=job.status,
            reason=job.reason,
            spec=self._spec(job),
            workers=job.workers,
            node=job.node,
            attempts=job.attempts,
            created_at=job.created_at,
            started_at=job.started_at,
            finished_at=job.finished_at,
            progress=progress_of(
                rows,
                int(job.spec["steps"]),
                self.runner.live_workers(job.id),
                self.runner.phase(job.id),
            ),
            has_checkpoint=key[-1],
        )
        body = shown.model_dump_json().encode()
        with self._lock:
            self._views[job.id] = (key, shown, body)
            self._views.move_to_end(job.id)
            while len(self._views) > self.capacity:
                self._paths.pop(self._views.popitem(last=False)[0], None)
        return shown, body


def views_of(request: Request) -> JobViews:
    views: JobViews = request.app.state.views
    return views


def public(request: Request, job: Job) -> JobPublic:
    return views_of(request).view(job)[0]


def public_json(request: Request, job: Job) -> bytes:
    return views_of(request).view(job)[1]


def job_or_404(store: JobStore, job_id: str) -> Job:
    job = store.get(job_id)
    if job is None:
        raise Problem(404, f"job_id: no job '{job_id}'")
    return job
