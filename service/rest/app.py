"""The app factory and its lifespan.

``create_app(settings)`` builds the app and opens nothing. Its lifespan takes the data
directory for this process alone, opens the job store, and starts the job runner (which
resumes what an earlier life left running); on the way out it stops the runner, which
interrupts the job processes (their jobs resume on the next start), then closes the store.
"""

from __future__ import annotations

import asyncio
from collections.abc import AsyncIterator
from contextlib import asynccontextmanager
from typing import Any

from fastapi import FastAPI
from fastapi.staticfiles import StaticFiles

from service.progress import MetricsReader
from service.rest.errors import add_problem_handlers
from service.rest.fastpath import CachedJobReads
from service.rest.feed import JobFeed
from service.rest.limits import document_limits
from service.rest.public import JobViews
from service.rest.routes import RESOURCES
from service.runner import JobRunner, RunnerSettings
from service.settings import ServiceSettings
from service.store import JobStore, exclusive_data_dir
from service.transport.router import RouterError


def create_app(settings: ServiceSettings) -> FastAPI:
    """The service for these settings; its store and runner open when it starts."""
    app = FastAPI(
        title="Shepherd",
        summary="Training jobs for reinforcement learning with a guiding controller.",
        version="0.1.0",
        lifespan=_lifespan,
    )
    app.state.settings = settings
    add_problem_handlers(app)
    app.add_middleware(CachedJobReads)
    for routes in RESOURCES:
        app.include_router(routes)
    app.mount("/static", StaticFiles(packages=[("service.rest", "static")]), name="static")

    def openapi() -> dict[str, Any]:
        if app.openapi_schema is None:
            document_limits(FastAPI.openapi(app), settings)  # FastAPI keeps what it made
        return app.openapi_schema  # type: ignore[return-value]

    app.openapi = openapi  # type: ignore[method-assign]
    return app


@asynccontextmanager
async def _lifespan(app: FastAPI) -> AsyncIterator[None]:
    settings: ServiceSettings = app.state.settings
    with exclusive_data_dir(settings.data_dir):
        try:
            async with _store_and_runner(app, settings):
                yield
        except RouterError as exc:
            app.state.startup_error = exc  # for serve() to report in one line
            raise


@asynccontextmanager
async def _store_and_runner(app: FastAPI, settings: ServiceSettings) -> AsyncIterator[None]:
    store = JobStore(settings.store_path)
    runner = JobRunner(
        store,
        RunnerSettings(
            data_dir=settings.data_dir,
            max_jobs=settings.max_jobs,
            poll_seconds=settings.poll_seconds,
            stop_grace_seconds=settings.stop_grace_seconds,
            worker_listen=settings.worker_listen,
            max_workers_total=settings.max_workers_total,
            storage=settings.storage,
            ray_address=settings.ray_address,
        ),
    )
    try:
        runner.start()
    except BaseException:
        store.close()
        raise
    reader = MetricsReader()
    app.state.store, app.state.runner, app.state.reader = store, runner, reader
    app.state.views = JobViews(settings.runs_root, runner, reader)
    app.state.feed = JobFeed(app.state.views)
    try:
        yield
    finally:
        await asyncio.to_thread(runner.shutdown)
        store.close()
