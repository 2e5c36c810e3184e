"""Server-sent events: a job's (its metrics rows as they are written, its status changes,
and an end), and every job's changes (``GET /events``, what the jobs table follows)."""

from __future__ import annotations

import asyncio
import json
import re
from collections.abc import AsyncIterator
from typing import Annotated

from fastapi import APIRouter, Header, Query, Request
from fastapi.responses import StreamingResponse

from service.rest.deps import READ, ROUTE_CHECKS, JobId, StoreDep
from service.rest.errors import PROBLEMS, Problem
from service.rest.feed import FEED_EVENT_ID, FEED_POLL_S, feed_of, feed_stream
from service.rest.public import job_or_404, metrics_rows, public
from service.store import JobStore

KEEP_ALIVE_S = 15.0
"""A comment line after this long without an event lets proxies, and a client that has
gone, be noticed."""

EVENT_ID = r"^[0-9]{0,18}$"
"""What ``Last-Event-ID`` may be: an id this stream sent (a row number), or empty (none)."""

routes = APIRouter(tags=["jobs"], responses=PROBLEMS, dependencies=ROUTE_CHECKS)


@routes.get(
    "/jobs/{job_id}/events",
    dependencies=READ,
    responses={200: {"content": {"text/event-stream": {}}}},
    response_class=StreamingResponse,
)
async def job_events(
    job_id: JobId,
    request: Request,
    store: StoreDep,
    last_event_id: Annotated[
        str,
        # Checked below, for the error to say what the id must be; the schema says it too.
        Header(alias="Last-Event-ID", json_schema_extra={"pattern": EVENT_ID}),
    ] = "",
) -> StreamingResponse:
    """Server-sent events: ``metrics`` (one per metrics row; its id is the row's number),
    ``status`` (on each change, with the progress) and a last ``end``. Reconnecting with
    ``Last-Event-ID`` continues after that row."""
    await asyncio.to_thread(job_or_404, store, job_id)
    if not re.fullmatch(EVENT_ID, last_event_id):
        raise Problem(422, "Last-Event-ID: must be an event id this stream sent")
    start = int(last_event_id or 0)
    return StreamingResponse(
        _event_stream(request, store, job_id, start, request.app.state.settings.poll_seconds),
        media_type="text/event-stream",
        headers={"Cache-Control": "no-cache"},
    )


async def _event_stream(
    request: Request, store: JobStore, job_id: str, sent: int, poll: float
) -> AsyncIterator[str]:
    last_status: str | None = None
    idle = 0.0
    while not await request.is_disconnected():
        job = await asyncio.to_thread(store.get, job_id)
        rows = await asyncio.to_thread(metrics_rows, request, job_id)
        for number in range(sent + 1, len(rows) + 1):
            yield f"id: {number}\nevent: metrics\ndata: {json.dumps(rows[number - 1])}\n\n"
            idle = 0.0
        sent = max(sent, len(rows))
        if job is None:
            yield 'event: end\ndata: {"status": "deleted"}\n\n'
            return
        if job.status != last_status:
            last_status = job.status
            current = await asyncio.to_thread(public, request, job)
            body = current.model_dump(mode="json", exclude={"spec"})
            yield f"event: status\ndata: {json.dumps(body)}\n\n"
        if job.terminal:
            yield f"event: end\ndata: {json.dumps({'status': job.status})}\n\n"
            return
        await asyncio.sleep(poll)
        idle += poll
        if idle >= KEEP_ALIVE_S:
            yield ": keep-alive\n\n"
            idle = 0.0


@routes.get(
    "/events",
    dependencies=READ,
    response_class=StreamingResponse,
    # A stream without an end while the service runs, which a schema fuzzer cannot read
    # to its end: the dashboard's, beside its pages, and documented in service/README.md.
    include_in_schema=False,
)
async def every_job_events(
    request: Request,
    store: StoreDep,
    limit: Annotated[int, Query(ge=1, le=500)] = 200,
    last_event_id: Annotated[str, Header(alias="Last-Event-ID")] = "",
) -> StreamingResponse:
    """Server-sent events of the newest ``limit`` jobs: ``jobs`` (their ids, newest
    first, and the total) on connecting and whenever they change, and ``job`` (a job as
    ``GET /jobs/{id}`` shows it) for every job on connecting and on each change after.
    Reconnecting with ``Last-Event-ID`` sends only the jobs changed since."""
    if not re.fullmatch(FEED_EVENT_ID, last_event_id):
        raise Problem(422, "Last-Event-ID: must be an event id this stream sent")
    after = feed_of(request).resumed_after(last_event_id)
    return StreamingResponse(
        feed_stream(
            request, store, limit, after, max(FEED_POLL_S, request.app.state.settings.poll_seconds)
        ),
        media_type="text/event-stream",
        headers={"Cache-Control": "no-cache"},
    )
