"""A job's life after it is submitted: stop it, resume it, delete it once it has ended."""

from __future__ import annotations

import shutil

from fastapi import APIRouter, Request, Response

from service.rest.deps import ROUTE_CHECKS, WRITE, JobId, RunnerDep, SettingsDep, StoreDep
from service.rest.errors import PROBLEMS, Problem
from service.rest.models import JobPublic
from service.rest.public import job_or_404, public
from service.runner import log_of, run_dir_of

routes = APIRouter(prefix="/jobs", tags=["jobs"], responses=PROBLEMS, dependencies=ROUTE_CHECKS)


@routes.post("/{job_id}/stop", response_model=JobPublic, dependencies=WRITE)
def stop_job(job_id: JobId, request: Request, store: StoreDep, runner: RunnerDep) -> JobPublic:
    """A queued job stops at once; a running one is interrupted and keeps its last
    checkpoint (status stopping, then stopped). Stopping a stopped job changes nothing."""
    job_or_404(store, job_id)
    stopped_at_once = store.transition(job_id, ("queued",), "stopped")
    if not stopped_at_once and store.transition(job_id, ("running",), "stopping"):
        runner.wake()
    job = job_or_404(store, job_id)
    if job.status in ("succeeded", "failed"):
        raise Problem(409, f"job_id: job '{job_id}' has already {job.status}")
    return public(request, job)


@routes.post("/{job_id}/resume", response_model=JobPublic, dependencies=WRITE)
def resume_job(job_id: JobId, request: Request, store: StoreDep, runner: RunnerDep) -> JobPublic:
    """A stopped or failed job is queued again and continues from its last checkpoint
    (its metrics rows up to it kept, once each); its reason is cleared. A job that is
    queued, running or succeeded is refused (409)."""
    job = job_or_404(store, job_id)
    if not store.transition(
        job_id, ("stopped", "failed"), "queued", reason=None, finished_at=None, pid=None
    ):
        job = job_or_404(store, job_id)
        raise Problem(
            409, f"job_id: job '{job_id}' is {job.status}; only a stopped or failed job resumes"
        )
    runner.wake()
    return public(request, job_or_404(store, job_id))


@routes.delete("/{job_id}", status_code=204, dependencies=WRITE)
def delete_job(job_id: JobId, store: StoreDep, settings: SettingsDep) -> Response:
    """A finished job, its run directory and its log; a job still going is refused."""
    job = job_or_404(store, job_id)
    if not job.terminal or not store.delete(job_id):
        raise Problem(409, f"job_id: job '{job_id}' is {job.status}; stop it first")
    shutil.rmtree(run_dir_of(settings.runs_root, job_id), ignore_errors=True)
    log_of(settings.runs_root, job_id).unlink(missing_ok=True)
    return Response(status_code=204)
