"""Every job's changes as one stream of server-sent events: what the jobs table follows.

``JobFeed`` numbers the changes of what the API shows of each job (``public.JobViews``):
a job's view that differs from the one it last saw gets the next revision. Every
connection asks it for the views newer than those it sent, so that a stream resumed with
``Last-Event-ID`` (``BOOT-REVISION``) sends only what changed while it was gone; an id
of another life of the service (another ``BOOT``) gets everything again.
"""

from __future__ import annotations

import asyncio
import json
import re
import secrets
import threading
from collections.abc import AsyncIterator

from fastapi import Request

from service.rest.public import JobViews
from service.store import Job, JobStore

FEED_EVENT_ID = r"^([0-9a-f]{8}-[0-9]{1,18})?$"
"""What ``Last-Event-ID`` may be for the feed: an id it sent, or empty (none)."""

FEED_POLL_S = 1.0
"""How often each stream looks at the jobs at most: every listed job's view is asked for
(a few ``stat`` calls each, made again only when it changed), so an open dashboard costs
the service less than a page polling ``GET /jobs``."""

KEEP_ALIVE_S = 15.0
"""A comment line after this long without an event lets a client that has gone be
noticed."""


class JobFeed:
    """The revision of each job's view: the service-wide count of changes when it last
    changed. Kept in memory; a new life of the service counts again, under a new boot."""

    def __init__(self, views: JobViews, capacity: int = 4096) -> None:
        self.views = views
        self.boot = secrets.token_hex(4)
        self.capacity = capacity
        self._revision = 0
        self._seen: dict[str, tuple[int, bytes]] = {}
        self._lock = threading.Lock()

    def changes(
        self, jobs: list[Job], after: int, entering: frozenset[str] = frozenset()
    ) -> list[tuple[int, bytes]]:
        """``(revision, view as JSON)`` of each of ``jobs`` whose view is newer than
        ``after`` or whose id is ``entering``, oldest change first; a view that changed
        since it was last seen is given the next revision first."""
        found = []
        for job in jobs:
            body = self.views.view(job)[1]
            with self._lock:
                seen = self._seen.get(job.id)
                if seen is None or seen[1] != body:
                    self._revision += 1
                    seen = self._seen[job.id] = (self._revision, body)
                    self._forget_oldest()
            if seen[0] > after or job.id in entering:
                found.append(seen)
        return sorted(found, key=lambda change: change[0])

    def _forget_oldest(self) -> None:
        # A job forgotten is sent again when next seen (a new revision): never lost.
        while len(self._seen) > self.capacity:
            oldest = min(self._seen, key=lambda job_id: self._seen[job_id][0])
            del self._seen[oldest]

    def resumed_after(self, last_event_id: str) -> int:
        """The revision a ``Last-Event-ID`` names: 0 (send everything) for none, or for an
        id of another life of the service."""
        found = re.fullmatch(r"([0-9a-f]{8})-([0-9]+)", last_event_id)
        if found is None or found[1] != self.boot:
            return 0
        return int(found[2])


def feed_of(request: Request) -> JobFeed:
    feed: JobFeed = request.app.state.feed
    return feed


async def feed_stream(
    request: Request, store: JobStore, limit: int, after: int, poll: float
) -> AsyncIterator[str]:
    """The events of ``GET /events``: ``jobs`` (the ids listed, newest first, and the
    total) on connecting and whenever they change, and ``job`` (one job's view) for each
    change, its id ``BOOT-REVISION``."""
    feed = feed_of(request)
    listed: tuple[list[str], int] | None = None
    # The ids listed before: a job newly listed is sent whole, whatever its revision
    # (one listed again once newer ones are deleted). On the first poll, ``after`` says.
    before: frozenset[str] | None = None
    idle = 0.0
    while not await request.is_disconnected():
        page, total = await asyncio.to_thread(store.page, None, limit, 0)
        ids = [job.id for job in page]
        if (ids, total) != listed:
            listed = (ids, total)
            yield f"event: jobs\ndata: {json.dumps({'ids': ids, 'total': total})}\n\n"
            idle = 0.0
        entering = frozenset() if before is None else frozenset(ids) - before
        before = frozenset(ids)
        for revision, body in await asyncio.to_thread(feed.changes, page, after, entering):
            yield f"id: {feed.boot}-{revision}\nevent: job\ndata: {body.decode()}\n\n"
            after = max(after, revision)
            idle = 0.0
        await asyncio.sleep(poll)
        idle += poll
        if idle >= KEEP_ALIVE_S:
            yield ": keep-alive\n\n"
            idle = 0.0
