"""The REST API: jobs, their progress, metrics, events and plots; workers; health.

``create_app(settings)`` builds the app; nothing is opened at import time. Its lifespan
opens the job store, resumes what an earlier life left running, and starts the job
runner; on the way out it interrupts the job processes, whose jobs then resume on the
next start. Routes are thin: the store (``service/store.py``) holds the jobs, the runner
(``service/runner.py``) their processes, and ``service/progress.py`` reads their metrics.

Errors are ``application/problem+json`` (RFC 9457) whose ``detail`` names the field at
fault, as ``shepherd train`` does on the command line.
"""

from __future__ import annotations

import asyncio
import json
import secrets
import shutil
from collections.abc import AsyncIterator, Sequence
from contextlib import asynccontextmanager
from functools import cache
from typing import Annotated, Any, Literal

from fastapi import APIRouter, Depends, FastAPI, Header, Path, Query, Request, Response
from fastapi.exceptions import RequestValidationError
from fastapi.responses import JSONResponse, StreamingResponse
from fastapi.security import HTTPAuthorizationCredentials, HTTPBearer
from pydantic import BaseModel, Field, ValidationError
from starlette.exceptions import HTTPException as StarletteHTTPException

from agent.config import TrainConfig
from controllers.guides import GuideError, Proficiency, resolve_guide
from controllers.tasks import GymTask, UnknownTaskError
from service.progress import MetricsReader, Progress, page_rows, progress_of, render_plot
from service.protocol import JobToken
from service.runner import JobRunner, RunnerSettings, log_of, run_dir_of
from service.settings import MAX_LOCAL_WORKERS, ServiceSettings
from service.store import IdempotencyConflict, Job, JobStore, exclusive_data_dir
from service.worker_router import RouterError

PROBLEM = "application/problem+json"
JobId = Annotated[str, Path(pattern=r"^j[0-9a-f]{12}$", description="A job id, as POST /jobs gave")]
Status = Literal["queued", "running", "stopping", "succeeded", "failed", "stopped"]


class Problem(Exception):
    """An error answer: its status and a detail that names what is wrong."""

    def __init__(self, status: int, detail: str, headers: dict[str, str] | None = None) -> None:
        super().__init__(detail)
        self.status = status
        self.detail = detail
        self.headers = headers


class ProblemBody(BaseModel):
    type: str = "about:blank"
    title: str
    status: int
    detail: str


class JobCreate(TrainConfig):
    """A job: its spec (``shepherd train --config``'s), and where its episodes are simulated.

    ``workers`` is the job's and not the spec's: the episodes, and so the run's metrics, are
    the same on workers as in the job process, and a resume on other workers must not
    disagree with the stored run."""

    workers: int | None = Field(
        None,
        ge=0,
        le=MAX_LOCAL_WORKERS,
        description="Local simulator worker processes over Zenoh (0: the job process collects "
        "its own episodes; default: the service's --workers). With workers, remote ones may "
        "join through the service's router (shepherd serve --worker-listen).",
    )

    def spec(self) -> TrainConfig:
        return TrainConfig.model_validate(self.model_dump(exclude={"workers"}))


class JobPublic(BaseModel):
    id: str
    status: Status
    reason: str | None
    spec: TrainConfig
    workers: int
    """Its local simulator worker processes (0: it collects in its own process)."""
    attempts: int
    """How many times a process was started for it (a resume after a restart adds one)."""
    created_at: float
    started_at: float | None
    finished_at: float | None
    progress: Progress


class JobPage(BaseModel):
    items: list[JobPublic]
    total: int
    limit: int
    offset: int


class MetricsPage(BaseModel):
    job_id: str
    rows: list[dict[str, Any]]
    next_after_step: int | None
    """Pass as ``after_step`` for the next page; None when this page reaches the end so far."""


class Worker(BaseModel):
    kind: Literal["job-process", "simulator"]
    """A running job's ``shepherd train`` process, or one of its simulator workers."""
    job_id: str
    pid: int | None
    """The process id on this machine; None for a remote simulator worker."""
    started_at: float | None = None
    """When the service started the job process (simulator workers: None)."""
    worker_id: str | None = None
    """A simulator worker's id (``local0-PID`` for the job's own, else the remote's)."""
    live: bool = True
    """A simulator worker that was lost (its process exited, it went silent) is not."""
    episodes: int | None = None
    """Episodes the job took from the simulator worker so far."""
    lost: str | None = None
    """Why the job lost the simulator worker."""


class Workers(BaseModel):
    workers: list[Worker]
    worker_listen: list[str]
    """Where remote simulator workers connect (shepherd serve --worker-listen); empty: none."""
    note: str


class WorkerToken(BaseModel):
    """The job's token file for ``shepherd worker --token-file``: it admits a worker to the
    job, so only the service's token holders get it."""

    shepherd_job: str
    secret: str
    connect: list[str]
    """The service's endpoints for workers, as it listens (replace 0.0.0.0 with its host)."""


class Health(BaseModel):
    status: Literal["ok"]
    jobs: dict[str, int]
    max_jobs: int


def _problem_response(status: int, detail: str, headers: dict[str, str] | None = None) -> Response:
    title = {400: "Bad Request", 401: "Unauthorized", 403: "Forbidden", 404: "Not Found",
             405: "Method Not Allowed", 409: "Conflict", 422: "Unprocessable Content"}  # fmt: skip
    body = ProblemBody(title=title.get(status, "Error"), status=status, detail=detail)
    return JSONResponse(body.model_dump(), status_code=status, media_type=PROBLEM, headers=headers)


def _field_errors(errors: Sequence[Any]) -> str:
    parts = []
    for err in errors:
        loc = [str(p) for p in err["loc"]]
        if loc[:1] == ["body"] and len(loc) > 1:
            loc = loc[1:]  # the spec's own field names, as the CLI prints them
        msg = str(err["msg"]).removeprefix("Value error, ")
        if err["type"] == "extra_forbidden":
            msg = "unknown setting"
        parts.append(f"{'.'.join(loc)}: {msg}")
    return "; ".join(parts)


_PROBLEMS: dict[int | str, dict[str, Any]] = {
    code: {"model": ProblemBody, "content": {PROBLEM: {}}, "description": what}
    for code, what in [
        (401, "No bearer token"),
        (403, "Wrong bearer token"),
        (404, "No such job"),
        (409, "Conflict with the job's state"),
        (422, "Invalid request; the detail names the field"),
    ]
}


@cache
def _known_task(env_id: str) -> None:
    # Raises UnknownTaskError naming close matches, or what makes the task untrainable;
    # cached once good, so a task's environment is built once per service.
    GymTask(env_id).env.close()


def guide_module_allowed(guide: str, allowed: Sequence[str]) -> bool:
    """Whether the module of ``package.module:name`` is one of ``allowed`` or inside one."""
    module = guide.partition(":")[0]
    return any(module == name or module.startswith(name + ".") for name in allowed)


def check_runnable(cfg: TrainConfig, guide_modules: Sequence[str] = ()) -> None:
    """What ``shepherd train`` would refuse before training: an unknown task, a guide that
    does not resolve. Raised here, the job is never stored. A guide named by import path
    is imported only from ``guide_modules``: the import runs that module's code in the
    service, with the service's rights."""
    try:
        _known_task(cfg.task)
    except UnknownTaskError as exc:
        raise Problem(422, f"task: {exc}") from None
    if cfg.method != "none":
        g = cfg.guidance
        if g.guide and not guide_module_allowed(g.guide, guide_modules):
            allowed = ", ".join(guide_modules) or "none"
            raise Problem(
                422,
                f"guidance.guide: '{g.guide}' is not in a module this service imports guides "
                f"from (allowed: {allowed}; start it with shepherd serve --guide-module PACKAGE)",
            )
        try:
            resolve_guide(cfg.task, g.guide, Proficiency(g.gain_scale, g.noise_std, g.random_prob))
        except GuideError as exc:
            raise Problem(422, f"guidance.guide: {exc}") from None


# -- dependencies ------------------------------------------------------------------
# They do no I/O, so they are coroutines: FastAPI would run plain functions on its thread
# pool, a thread hop each per request.

_bearer = HTTPBearer(auto_error=False, description="The service's token (shepherd serve)")
Credentials = Annotated[HTTPAuthorizationCredentials | None, Depends(_bearer)]


async def settings_of(request: Request) -> ServiceSettings:
    return request.app.state.settings


async def store_of(request: Request) -> JobStore:
    return request.app.state.store


async def runner_of(request: Request) -> JobRunner:
    return request.app.state.runner


Settings = Annotated[ServiceSettings, Depends(settings_of)]
Store = Annotated[JobStore, Depends(store_of)]
Runner = Annotated[JobRunner, Depends(runner_of)]


def _authorize(settings: ServiceSettings, credentials: HTTPAuthorizationCredentials | None) -> None:
    if credentials is None:
        raise Problem(
            401,
            "Authorization: a bearer token is required ('Authorization: Bearer TOKEN')",
            {"WWW-Authenticate": "Bearer"},
        )
    token = settings.token.get_secret_value().encode()
    if not secrets.compare_digest(credentials.credentials.encode(), token):
        raise Problem(403, "Authorization: the bearer token is wrong")


async def require_write(settings: Settings, credentials: Credentials) -> None:
    _authorize(settings, credentials)


async def require_read(settings: Settings, credentials: Credentials) -> None:
    if not settings.open_reads:
        _authorize(settings, credentials)


async def strict_spec(request: Request) -> None:
    """The spec as JSON means it: ``false`` is not a number and ``"5"`` not an integer.
    (The config's own validation is lax, for ``--set`` on the command line.)"""
    try:
        JobCreate.model_validate_json(await request.body(), strict=True)
    except ValidationError as exc:
        errors = [{**e, "loc": ("body", *e["loc"])} for e in exc.errors()]
        raise Problem(422, _field_errors(errors)) from None


async def reject_unknown_query(request: Request) -> None:
    """A misspelt query parameter (``?statuss=failed``) is an error, not silently ignored."""
    route = request.scope.get("route")
    known = {p.alias for p in getattr(getattr(route, "dependant", None), "query_params", [])}
    for dep in getattr(getattr(route, "dependant", None), "dependencies", []):
        known |= {p.alias for p in dep.query_params}
    unknown = sorted(set(request.query_params) - known)
    if unknown:
        raise Problem(422, f"query.{unknown[0]}: unknown query parameter")


WRITE = [Depends(require_write)]
READ = [Depends(require_read)]


def metrics_rows(request: Request, job_id: str) -> list[dict[str, Any]]:
    reader: MetricsReader = request.app.state.reader
    return reader.rows(run_dir_of(request.app.state.settings.data_dir, job_id) / "metrics.jsonl")


def public(request: Request, job: Job) -> JobPublic:
    rows = metrics_rows(request, job.id)
    progress = progress_of(
        rows, int(job.spec["steps"]), request.app.state.runner.live_workers(job.id)
    )
    return JobPublic(
        id=job.id,
        status=job.status,
        reason=job.reason,
        spec=TrainConfig.model_validate(job.spec),
        workers=job.workers,
        attempts=job.attempts,
        created_at=job.created_at,
        started_at=job.started_at,
        finished_at=job.finished_at,
        progress=progress,
    )


def job_or_404(store: JobStore, job_id: str) -> Job:
    job = store.get(job_id)
    if job is None:
        raise Problem(404, f"job_id: no job '{job_id}'")
    return job


# -- routes --------------------------------------------------------------------------

jobs = APIRouter(
    prefix="/jobs",
    tags=["jobs"],
    responses=_PROBLEMS,
    dependencies=[Depends(reject_unknown_query)],
)
system = APIRouter(tags=["service"], dependencies=[Depends(reject_unknown_query)])


@jobs.post(
    "",
    status_code=201,
    response_model=JobPublic,
    dependencies=[*WRITE, Depends(strict_spec)],
    responses={200: {"model": JobPublic, "description": "The job this key made before"}},
)
def submit_job(
    body: JobCreate,
    request: Request,
    response: Response,
    store: Store,
    runner: Runner,
    settings: Settings,
    idempotency_key: Annotated[
        str | None,
        Header(
            alias="Idempotency-Key",
            min_length=1,
            max_length=200,
            description="Same key and spec: the same job; same key, another spec: 409.",
        ),
    ] = None,
) -> JobPublic:
    """A training job; the spec is ``shepherd train --config``'s (agent/config.py), and
    ``workers`` the job's local simulator worker processes."""
    spec = body.spec()
    check_runnable(spec, settings.guide_modules)
    workers = settings.workers if body.workers is None else body.workers
    try:
        job, created = store.create(spec.model_dump(mode="json"), idempotency_key, workers)
    except IdempotencyConflict as exc:
        raise Problem(
            409,
            f"Idempotency-Key: already used for job '{exc.job_id}' with another spec or workers",
        ) from None
    if created:
        runner.wake()
    else:
        response.status_code = 200
    return public(request, job)


@jobs.get("", response_model=JobPage, dependencies=READ)
def list_jobs(
    request: Request,
    store: Store,
    status: Status | None = None,
    limit: Annotated[int, Query(ge=1, le=500)] = 50,
    offset: Annotated[int, Query(ge=0, le=2**62)] = 0,
) -> JobPage:
    """Newest first."""
    page, total = store.page(status, limit, offset)
    return JobPage(
        items=[public(request, j) for j in page], total=total, limit=limit, offset=offset
    )


@jobs.get("/{job_id}", response_model=JobPublic, dependencies=READ)
def get_job(job_id: JobId, request: Request, store: Store) -> JobPublic:
    return public(request, job_or_404(store, job_id))


@jobs.get("/{job_id}/metrics", response_model=MetricsPage, dependencies=READ)
def get_metrics(
    job_id: JobId,
    request: Request,
    store: Store,
    after_step: Annotated[int, Query(ge=0, le=2**62)] = 0,
    limit: Annotated[int, Query(ge=1, le=10_000)] = 1000,
    kind: Literal["train", "eval"] | None = None,
) -> MetricsPage:
    """The run's metrics rows with ``env_steps > after_step``, in order."""
    job_or_404(store, job_id)
    rows, next_after = page_rows(metrics_rows(request, job_id), after_step, limit, kind)
    return MetricsPage(job_id=job_id, rows=rows, next_after_step=next_after)


@jobs.get(
    "/{job_id}/events",
    dependencies=READ,
    responses={200: {"content": {"text/event-stream": {}}}},
    response_class=StreamingResponse,
)
async def job_events(
    job_id: JobId,
    request: Request,
    store: Store,
    last_event_id: Annotated[str | None, Header(alias="Last-Event-ID")] = None,
) -> StreamingResponse:
    """Server-sent events: ``metrics`` (one per metrics row; its id is the row's number),
    ``status`` (on each change, with the progress) and a last ``end``. Reconnecting with
    ``Last-Event-ID`` continues after that row."""
    await asyncio.to_thread(job_or_404, store, job_id)
    try:
        start = max(int(last_event_id or 0), 0)
    except ValueError:
        raise Problem(422, "Last-Event-ID: must be an event id this stream sent") from None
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
        if idle >= 15.0:
            yield ": keep-alive\n\n"  # lets proxies, and a client that has gone, be noticed
            idle = 0.0


@jobs.get(
    "/{job_id}/plot.png",
    dependencies=READ,
    responses={200: {"content": {"image/png": {}}}},
    response_class=Response,
)
def job_plot(job_id: JobId, request: Request, store: Store) -> Response:
    """Test success rate against env steps, with BC loss and filter fraction if logged."""
    job = job_or_404(store, job_id)
    rows = metrics_rows(request, job_id)
    if not any(r.get("kind") == "eval" for r in rows):
        raise Problem(409, f"job_id: job '{job_id}' has no evaluation yet")
    spec = job.spec
    title = f"{spec['task']} {spec['method']} seed {spec['seed']} ({job_id})"
    return Response(render_plot(rows, title), media_type="image/png")


@jobs.post("/{job_id}/stop", response_model=JobPublic, dependencies=WRITE)
def stop_job(job_id: JobId, request: Request, store: Store, runner: Runner) -> JobPublic:
    """A queued job stops at once; a running one is interrupted and keeps its last
    checkpoint (status stopping, then stopped). Stopping a stopped job changes nothing."""
    job_or_404(store, job_id)
    stopped_at_once = store.transition(job_id, ("queued",), "stopped")
    if not stopped_at_once and store.transition(job_id, ("running",), "stopping"):
        runner.wake()
    job = job_or_404(store, job_id)
    if job.status in ("succeeded", "failed"):
        raise Problem(409, f"job_id: job '{job_id}' has already {job.status}")
    return public(request, job)


@jobs.post("/{job_id}/resume", response_model=JobPublic, dependencies=WRITE)
def resume_job(job_id: JobId, request: Request, store: Store, runner: Runner) -> JobPublic:
    """A stopped or failed job is queued again and continues from its last checkpoint
    (its metrics rows up to it kept, once each); its reason is cleared. A job that is
    queued, running or succeeded is refused (409)."""
    job = job_or_404(store, job_id)
    if not store.transition(
        job_id, ("stopped", "failed"), "queued", reason=None, finished_at=None, pid=None
    ):
        job = job_or_404(store, job_id)
        raise Problem(
            409, f"job_id: job '{job_id}' is {job.status}; only a stopped or failed job resumes"
        )
    runner.wake()
    return public(request, job_or_404(store, job_id))


@jobs.delete("/{job_id}", status_code=204, dependencies=WRITE)
def delete_job(job_id: JobId, store: Store, settings: Settings) -> Response:
    """A finished job, its run directory and its log; a job still going is refused."""
    job = job_or_404(store, job_id)
    if not job.terminal or not store.delete(job_id):
        raise Problem(409, f"job_id: job '{job_id}' is {job.status}; stop it first")
    shutil.rmtree(run_dir_of(settings.data_dir, job_id), ignore_errors=True)
    log_of(settings.data_dir, job_id).unlink(missing_ok=True)
    return Response(status_code=204)


@jobs.get("/{job_id}/worker-token", response_model=WorkerToken, dependencies=WRITE)
def worker_token(job_id: JobId, store: Store, settings: Settings) -> WorkerToken:
    """The job's token file, for a remote ``shepherd worker --connect ENDPOINT --token-file``.
    It lets its holder submit episodes to the job, so it needs the write token even with
    ``--open-reads``. The job process makes it when it starts its workers."""
    job = job_or_404(store, job_id)
    if not settings.worker_listen:
        raise Problem(
            409, "job_id: this service takes no remote workers; start it with --worker-listen"
        )
    if job.terminal:
        raise Problem(409, f"job_id: job '{job_id}' has {job.status}; it takes no more workers")
    if job.workers == 0:
        raise Problem(
            409,
            f"job_id: job '{job_id}' collects in its own process (workers 0); "
            "submit it with workers to take remote ones",
        )
    path = run_dir_of(settings.data_dir, job_id) / "workers" / "job.token"
    try:
        token = JobToken.read(path)
    except ValueError:
        # Not written yet (queued, or starting), or gone with a deleted job.
        raise Problem(
            409, f"job_id: job '{job_id}' is {job.status} and has no worker token yet"
        ) from None
    return WorkerToken(
        shepherd_job=token.job, secret=token.secret.hex(), connect=list(settings.worker_listen)
    )


@system.get("/workers", response_model=Workers, dependencies=READ, responses=_PROBLEMS)
def workers(runner: Runner, settings: Settings) -> Workers:
    """What trains now: each running job's process, and its simulator workers over Zenoh
    (live, and those it lost), as the job process last wrote them."""
    listen = list(settings.worker_listen)
    where = (
        f"remote workers connect to {', '.join(listen)} with a job's worker token"
        if listen
        else "no remote workers (shepherd serve --worker-listen ENDPOINT takes them)"
    )
    return Workers(
        workers=[Worker(**w) for w in runner.live()],
        worker_listen=listen,
        note=f"job processes and their simulator workers; {where}",
    )


@system.get("/healthz", response_model=Health)
def healthz(store: Store, settings: Settings) -> Health:
    return Health(status="ok", jobs=store.counts(), max_jobs=settings.max_jobs)


# -- the app -------------------------------------------------------------------------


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
        ),
    )
    try:
        runner.start()
    except BaseException:
        store.close()
        raise
    app.state.store, app.state.runner, app.state.reader = store, runner, MetricsReader()
    try:
        yield
    finally:
        await asyncio.to_thread(runner.shutdown)
        store.close()


async def _on_problem(_: Request, exc: Exception) -> Response:
    assert isinstance(exc, Problem)
    return _problem_response(exc.status, exc.detail, exc.headers)


async def _on_invalid(_: Request, exc: Exception) -> Response:
    assert isinstance(exc, RequestValidationError)
    return _problem_response(422, _field_errors(exc.errors()))


async def _on_http(_: Request, exc: Exception) -> Response:
    assert isinstance(exc, StarletteHTTPException)
    return _problem_response(exc.status_code, str(exc.detail), dict(exc.headers or {}))


def create_app(settings: ServiceSettings) -> FastAPI:
    """The service for these settings; its store and runner open when it starts."""
    app = FastAPI(
        title="Shepherd",
        summary="Training jobs for reinforcement learning with a guiding controller.",
        version="0.1.0",
        lifespan=_lifespan,
    )
    app.state.settings = settings
    app.add_exception_handler(Problem, _on_problem)
    app.add_exception_handler(RequestValidationError, _on_invalid)
    app.add_exception_handler(StarletteHTTPException, _on_http)
    app.include_router(jobs)
    app.include_router(system)
    return app


def serve(settings: ServiceSettings) -> None:
    """Run the service until SIGINT or SIGTERM (uvicorn's graceful shutdown)."""
    import uvicorn

    app = create_app(settings)
    config = uvicorn.Config(
        app,
        host=settings.host,
        port=settings.port,
        log_level="info",
        # An open event stream would otherwise hold a graceful shutdown forever.
        timeout_graceful_shutdown=5,
    )
    try:
        uvicorn.Server(config).run()
    except SystemExit:
        # uvicorn exits on a failed startup, after logging it: a user error (the workers'
        # router's port taken) ends as the CLI's one line instead.
        error = getattr(app.state, "startup_error", None)
        if error is not None:
            raise error from None
        raise
