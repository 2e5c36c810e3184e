"""The service's health: job counts by status; no token needed."""

from __future__ import annotations

from fastapi import APIRouter

from service.rest.deps import ROUTE_CHECKS, SettingsDep, StoreDep
from service.rest.models import Health

routes = APIRouter(tags=["service"], dependencies=ROUTE_CHECKS)


@routes.get("/healthz", response_model=Health)
def healthz(store: StoreDep, settings: SettingsDep) -> Health:
    return Health(status="ok", jobs=store.counts(), max_jobs=settings.max_jobs)
