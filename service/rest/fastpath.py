"""``GET /jobs/{id}`` answered in front of FastAPI's routing, for the one case a page of
live jobs asks for over and over: a well-formed id, no query, a caller the route would
let read, a job that exists. Its answer is the route's, from the same cache
(``public.JobViews``).

Anything else (another path or method, a query, a caller without the token, an unknown
job) goes on to the app, which answers as it always does: the fast path only serves what
the route would serve, so it takes nothing from the checks. Whom it serves is decided by
the routes' own rule (``deps.may_read`` asks ``deps.authorize_read``, as ``deps.READ``
does), not by a copy of it.
Routing and solving the route's dependencies cost more than the cached answer itself.
"""

from __future__ import annotations

import re

from starlette.requests import Request
from starlette.types import ASGIApp, Receive, Scope, Send

from service.rest.deps import may_read
from service.rest.public import views_of
from service.store import JobStore

_JOB = re.compile(r"/jobs/(j[0-9a-f]{12})")
"""The path of ``GET /jobs/{id}`` with an id that ``deps.JobId`` takes."""


class CachedJobReads:
    """ASGI middleware: the fast path of ``GET /jobs/{id}``."""

    def __init__(self, app: ASGIApp) -> None:
        self.app = app

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        if scope["type"] == "http" and scope["method"] == "GET" and not scope["query_string"]:
            match = _JOB.fullmatch(scope["path"])
            if match is not None and await self._answer(scope, send, match[1]):
                return
        await self.app(scope, receive, send)

    async def _answer(self, scope: Scope, send: Send, job_id: str) -> bool:
        request = Request(scope)
        state = request.app.state
        if not hasattr(state, "views") or not await may_read(request, state.settings):
            return False
        store: JobStore = state.store
        job = store.get(job_id)
        if job is None:
            return False  # the route's 404
        body = views_of(request).view(job)[1]
        headers = [
            (b"content-type", b"application/json"),
            (b"content-length", str(len(body)).encode()),
        ]
        await send({"type": "http.response.start", "status": 200, "headers": headers})
        await send({"type": "http.response.body", "body": body})
        return True
