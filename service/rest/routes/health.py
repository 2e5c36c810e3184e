"""The service's health: job counts by status, and on a cluster whether its head answers;
no token needed."""

from __future__ import annotations

from fastapi import APIRouter

from service.rest.deps import ROUTE_CHECKS, RunnerDep, SettingsDep, StoreDep
from service.rest.models import Health

routes = APIRouter(tags=["service"], dependencies=ROUTE_CHECKS)


@routes.get("/healthz", response_model=Health)
def healthz(store: StoreDep, settings: SettingsDep, runner: RunnerDep) -> Health:
    lost = runner.cluster_lost
    return Health(
        status="ok" if lost is None else "cluster-lost",
        jobs=store.counts(),
        max_jobs=settings.max_jobs,
        cluster=settings.ray_address,
        cluster_lost=lost,
    )
