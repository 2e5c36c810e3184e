"""A job's log: the tail of its process's output (``DATA_DIR/runs/JOB.log``)."""

from __future__ import annotations

from pathlib import Path
from typing import Annotated

from fastapi import APIRouter, Query
from fastapi.responses import PlainTextResponse

from service.rest.deps import READ, ROUTE_CHECKS, JobId, SettingsDep, StoreDep
from service.rest.errors import PROBLEMS
from service.rest.public import job_or_404
from service.runner import log_of

routes = APIRouter(prefix="/jobs", tags=["jobs"], responses=PROBLEMS, dependencies=ROUTE_CHECKS)


@routes.get(
    "/{job_id}/log",
    dependencies=READ,
    response_class=PlainTextResponse,
    responses={200: {"content": {"text/plain": {}}}},
)
def job_log(
    job_id: JobId,
    store: StoreDep,
    settings: SettingsDep,
    tail_bytes: Annotated[int, Query(ge=1, le=1 << 20)] = 16_384,
) -> PlainTextResponse:
    """The last ``tail_bytes`` of the job process's output, from a whole line; empty
    before its first start."""
    job_or_404(store, job_id)
    return PlainTextResponse(tail(log_of(settings.runs_root, job_id), tail_bytes))


def tail(path: Path, size: int) -> str:
    """The last ``size`` bytes of a file from its first whole line in them."""
    try:
        with path.open("rb") as f:
            end = f.seek(0, 2)
            f.seek(max(end - size, 0))
            data = f.read(size)
    except FileNotFoundError:
        return ""
    if end > size and b"\n" in data:
        data = data[data.index(b"\n") + 1 :]  # from a whole line
    return data.decode("utf-8", errors="replace")
