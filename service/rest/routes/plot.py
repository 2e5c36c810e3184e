"""A job's plot: test success rate against env steps."""

from __future__ import annotations

from fastapi import APIRouter, Request, Response

from service.progress import render_plot
from service.rest.deps import READ, ROUTE_CHECKS, JobId, StoreDep
from service.rest.errors import PROBLEMS, Problem
from service.rest.public import job_or_404, metrics_rows

routes = APIRouter(prefix="/jobs", tags=["jobs"], responses=PROBLEMS, dependencies=ROUTE_CHECKS)


@routes.get(
    "/{job_id}/plot.png",
    dependencies=READ,
    responses={200: {"content": {"image/png": {}}}},
    response_class=Response,
)
def job_plot(job_id: JobId, request: Request, store: StoreDep) -> Response:
    """Test success rate against env steps, with BC loss and filter fraction if logged."""
    job = job_or_404(store, job_id)
    rows = metrics_rows(request, job_id)
    if not any(r.get("kind") == "eval" for r in rows):
        raise Problem(409, f"job_id: job '{job_id}' has no evaluation yet")
    spec = job.spec
    title = f"{spec['task']} {spec['method']} seed {spec['seed']} ({job_id})"
    return Response(render_plot(rows, title), media_type="image/png")
