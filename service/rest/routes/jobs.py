"""Jobs: submit one, list them, read one."""

from __future__ import annotations

from typing import Annotated

from fastapi import APIRouter, Depends, Header, Query, Request, Response

from service.rest.admission import check_runnable
from service.rest.deps import (
    READ,
    ROUTE_CHECKS,
    WRITE,
    JobId,
    RunnerDep,
    SettingsDep,
    StoreDep,
    strict_spec,
)
from service.rest.errors import PROBLEMS, Problem
from service.rest.limits import check_limits
from service.rest.models import JobCreate, JobPage, JobPublic, Status
from service.rest.public import job_or_404, public, public_json
from service.store import IdempotencyConflict

routes = APIRouter(prefix="/jobs", tags=["jobs"], responses=PROBLEMS, dependencies=ROUTE_CHECKS)


@routes.post(
    "",
    status_code=201,
    response_model=JobPublic,
    dependencies=[*WRITE, Depends(strict_spec)],
    responses={
        200: {"model": JobPublic, "description": "The job this key made before"},
        400: {**PROBLEMS[422], "description": "The body is not JSON"},
    },
)
def submit_job(
    body: JobCreate,
    request: Request,
    response: Response,
    store: StoreDep,
    runner: RunnerDep,
    settings: SettingsDep,
    idempotency_key: Annotated[
        str | None,
        Header(
            alias="Idempotency-Key",
            min_length=1,
            max_length=200,
            description="Same key and spec: the same job; same key, another spec: 409.",
        ),
    ] = None,
) -> JobPublic:
    """A training job; the spec is ``shepherd train --config``'s (agent/config.py), and
    ``workers`` the job's local simulator worker processes."""
    check_limits(body, settings)
    spec = body.spec()
    check_runnable(spec, settings.guide_modules, settings.task_modules)
    workers = settings.workers if body.workers is None else body.workers
    try:
        job, created = store.create(spec.model_dump(mode="json"), idempotency_key, workers)
    except IdempotencyConflict as exc:
        raise Problem(
            409,
            f"Idempotency-Key: already used for job '{exc.job_id}' with another spec or workers",
        ) from None
    if created:
        runner.wake()
    else:
        response.status_code = 200
    return public(request, job)


# The reads below are coroutines: a store read and a few stat calls, with each job's
# JSON made once per change (public.JobViews), cost less than a thread hop each.


@routes.get("", response_model=JobPage, dependencies=READ)
async def list_jobs(
    request: Request,
    store: StoreDep,
    status: Status | None = None,
    limit: Annotated[int, Query(ge=1, le=500)] = 50,
    offset: Annotated[int, Query(ge=0, le=2**62)] = 0,
) -> Response:
    """Newest first."""
    page, total = store.page(status, limit, offset)
    items = b",".join(public_json(request, j) for j in page)
    tail = f'],"total":{total},"limit":{limit},"offset":{offset}}}'.encode()
    return Response(b'{"items":[' + items + tail, media_type="application/json")


@routes.get("/{job_id}", response_model=JobPublic, dependencies=READ)
async def get_job(job_id: JobId, request: Request, store: StoreDep) -> Response:
    body = public_json(request, job_or_404(store, job_id))
    return Response(body, media_type="application/json")
