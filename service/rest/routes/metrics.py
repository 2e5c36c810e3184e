"""A job's metrics rows, paged by env step."""

from __future__ import annotations

from typing import Annotated, Literal

from fastapi import APIRouter, Query, Request

from service.progress import page_rows
from service.rest.deps import READ, ROUTE_CHECKS, JobId, StoreDep
from service.rest.errors import PROBLEMS
from service.rest.models import MetricsPage
from service.rest.public import job_or_404, metrics_rows

routes = APIRouter(prefix="/jobs", tags=["jobs"], responses=PROBLEMS, dependencies=ROUTE_CHECKS)


@routes.get("/{job_id}/metrics", response_model=MetricsPage, dependencies=READ)
def get_metrics(
    job_id: JobId,
    request: Request,
    store: StoreDep,
    after_step: Annotated[int, Query(ge=0, le=2**62)] = 0,
    limit: Annotated[int, Query(ge=1, le=10_000)] = 1000,
    kind: Literal["train", "eval"] | None = None,
) -> MetricsPage:
    """The run's metrics rows with ``env_steps > after_step``, in order."""
    job_or_404(store, job_id)
    rows, next_after = page_rows(metrics_rows(request, job_id), after_step, limit, kind)
    return MetricsPage(job_id=job_id, rows=rows, next_after_step=next_after)
