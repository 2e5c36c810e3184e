"""One router per resource; ``ROUTERS`` is the order the app includes them in.

The order is the OpenAPI document's (its paths, as ``/docs`` lists them) and the order in
which paths are matched; the paths do not overlap, so it changes no answer. A job's own
routes come first, then what reads its run, then what changes it, then the service's,
and last the dashboard's pages (outside the OpenAPI document).
"""

from __future__ import annotations

from fastapi import APIRouter

from service.rest.routes import (
    compare,
    dashboard,
    events,
    health,
    jobs,
    lifecycle,
    logs,
    metrics,
    plot,
    roa,
    video,
    workers,
)

ROUTERS: tuple[APIRouter, ...] = (
    jobs.router,
    metrics.router,
    events.router,
    plot.router,
    roa.router,
    video.router,
    logs.router,
    lifecycle.router,
    workers.router,
    health.router,
    compare.router,
    dashboard.router,
)
