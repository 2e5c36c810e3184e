"""A stored job as the API shows it, and the reads every job route shares: the job or a
404, and its run's metrics rows."""

from __future__ import annotations

from typing import Any

from fastapi import Request

from agent.config import TrainConfig
from service.progress import MetricsReader, progress_of
from service.rest.errors import Problem
from service.rest.models import JobPublic
from service.runner import run_dir_of
from service.store import Job, JobStore


def metrics_rows(request: Request, job_id: str) -> list[dict[str, Any]]:
    """The job's metrics rows so far, through the app's reader (it parses a file once per
    change)."""
    reader: MetricsReader = request.app.state.reader
    return reader.rows(run_dir_of(request.app.state.settings.data_dir, job_id) / "metrics.jsonl")


def public(request: Request, job: Job) -> JobPublic:
    rows = metrics_rows(request, job.id)
    runner = request.app.state.runner
    progress = progress_of(
        rows, int(job.spec["steps"]), runner.live_workers(job.id), runner.phase(job.id)
    )
    return JobPublic(
        id=job.id,
        status=job.status,
        reason=job.reason,
        spec=TrainConfig.model_validate(job.spec),
        workers=job.workers,
        attempts=job.attempts,
        created_at=job.created_at,
        started_at=job.started_at,
        finished_at=job.finished_at,
        progress=progress,
    )


def job_or_404(store: JobStore, job_id: str) -> Job:
    job = store.get(job_id)
    if job is None:
        raise Problem(404, f"job_id: no job '{job_id}'")
    return job
