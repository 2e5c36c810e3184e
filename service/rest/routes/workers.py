"""Simulator workers: what trains now, and a job's token that admits a remote worker."""

from __future__ import annotations

from fastapi import APIRouter

from service.rest.deps import READ, ROUTE_CHECKS, WRITE, JobId, RunnerDep, SettingsDep, StoreDep
from service.rest.errors import PROBLEMS, Problem
from service.rest.models import Worker, Workers, WorkerToken
from service.rest.public import job_or_404
from service.runner import run_dir_of
from service.transport.keys import JobToken

# No prefix or tags of its own: the token is a job's (under /jobs, tagged with them), the
# list the service's.
routes = APIRouter(dependencies=ROUTE_CHECKS)


@routes.get(
    "/jobs/{job_id}/worker-token",
    tags=["jobs"],
    response_model=WorkerToken,
    dependencies=WRITE,
    responses=PROBLEMS,
)
def worker_token(job_id: JobId, store: StoreDep, settings: SettingsDep) -> WorkerToken:
    """The job's token file, for a remote ``shepherd worker --connect ENDPOINT --token-file``.
    It lets its holder submit episodes to the job, so it needs the write token even with
    ``--open-reads``. The job process makes it when it starts its workers."""
    job = job_or_404(store, job_id)
    if not settings.worker_listen:
        raise Problem(
            409, "job_id: this service takes no remote workers; start it with --worker-listen"
        )
    if job.terminal:
        raise Problem(409, f"job_id: job '{job_id}' has {job.status}; it takes no more workers")
    if job.workers == 0:
        raise Problem(
            409,
            f"job_id: job '{job_id}' collects in its own process (workers 0); "
            "submit it with workers to take remote ones",
        )
    path = run_dir_of(settings.runs_root, job_id) / "workers" / "job.token"
    try:
        token = JobToken.read(path)
    except ValueError:
        # Not written yet (queued, or starting), or gone with a deleted job.
        raise Problem(
            409, f"job_id: job '{job_id}' is {job.status} and has no worker token yet"
        ) from None
    return WorkerToken(
        shepherd_job=token.job, secret=token.secret.hex(), connect=list(settings.worker_listen)
    )


@routes.get(
    "/workers", tags=["service"], response_model=Workers, dependencies=READ, responses=PROBLEMS
)
def workers(runner: RunnerDep, settings: SettingsDep) -> Workers:
    """What trains now: each running job's process, and its simulator workers over Zenoh
    (live, and those it lost), as the job process last wrote them."""
    listen = list(settings.worker_listen)
    where = (
        f"remote workers connect to {', '.join(listen)} with a job's worker token"
        if listen
        else "no remote workers (shepherd serve --worker-listen ENDPOINT takes them)"
    )
    return Workers(
        workers=[Worker(**w) for w in runner.live()],
        worker_listen=listen,
        note=f"job processes and their simulator workers; {where}",
    )
