"""One FastAPI ``APIRouter`` per resource, each module's ``routes``; ``RESOURCES`` is the
order the app includes them in. (In this code ``router`` names Zenoh's router alone:
``service/transport/router.py``.)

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

RESOURCES: tuple[APIRouter, ...] = (
    jobs.routes,
    metrics.routes,
    events.routes,
    plot.routes,
    roa.routes,
    video.routes,
    logs.routes,
    lifecycle.routes,
    workers.routes,
    health.routes,
    compare.routes,
    dashboard.routes,
)
