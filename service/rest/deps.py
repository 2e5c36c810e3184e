"""What routes are given: the settings, store and runner the app's lifespan opened, the
bearer-token checks, and the request checks that every route or the job body shares.

The dependencies do no I/O, so they are coroutines: FastAPI would run plain functions on
its thread pool, a thread hop each per request.

A browser that logged in to the dashboard carries its session cookie instead of the
token (``service.rest.session``): it reads, and it writes from the service's own origin.

The token checks return nothing and go in a route's ``dependencies`` (``WRITE``, ``READ``)
rather than its parameters: FastAPI solves those first, in order, so an unknown query
parameter is refused, then a caller without the token, before the body is looked at.

Who may read is decided in one place, ``authorize_read``: the routes' ``READ`` asks it, and
so does the fast path of ``GET /jobs/{id}`` (``service.rest.fastpath``, through
``may_read``), so that the two cannot come to disagree.
"""

from __future__ import annotations

import json
from typing import Annotated, Any

from fastapi import Depends, Path, Request
from fastapi.params import Depends as DependsParam
from fastapi.security import HTTPAuthorizationCredentials, HTTPBearer
from pydantic import ValidationError

from service.rest.errors import Problem, field_errors
from service.rest.models import JobCreate
from service.rest.session import check_same_origin, has_session, token_is_right
from service.runner import JobRunner
from service.settings import ServiceSettings
from service.store import JobStore

JobId = Annotated[str, Path(pattern=r"^j[0-9a-f]{12}$", description="A job id, as POST /jobs gave")]


async def settings_of(request: Request) -> ServiceSettings:
    return request.app.state.settings


async def store_of(request: Request) -> JobStore:
    return request.app.state.store


async def runner_of(request: Request) -> JobRunner:
    return request.app.state.runner


SettingsDep = Annotated[ServiceSettings, Depends(settings_of)]
StoreDep = Annotated[JobStore, Depends(store_of)]
RunnerDep = Annotated[JobRunner, Depends(runner_of)]

_bearer = HTTPBearer(auto_error=False, description="The service's token (shepherd serve)")
Credentials = Annotated[HTTPAuthorizationCredentials | None, Depends(_bearer)]


def _authorize(
    settings: ServiceSettings,
    request: Request,
    credentials: HTTPAuthorizationCredentials | None,
    write: bool,
) -> None:
    if credentials is None and has_session(request, settings):
        if write:
            check_same_origin(request)
        return
    if credentials is None:
        raise Problem(
            401,
            "Authorization: a bearer token is required ('Authorization: Bearer TOKEN')",
            {"WWW-Authenticate": "Bearer"},
        )
    if not token_is_right(settings, credentials.credentials):
        raise Problem(403, "Authorization: the bearer token is wrong")


async def require_write(settings: SettingsDep, request: Request, credentials: Credentials) -> None:
    _authorize(settings, request, credentials, write=True)


def authorize_read(
    settings: ServiceSettings,
    request: Request,
    credentials: HTTPAuthorizationCredentials | None,
) -> None:
    """The rule of who may read (GET) the service's data: anyone while reads are open
    (``--open-reads``, which then looks at no header); else the right bearer token, or no
    bearer token and the dashboard's session. A wrong bearer token is refused (403) even
    beside the session; nothing at all is a 401. ``credentials`` are as ``HTTPBearer``
    reads them: an ``Authorization`` of another scheme (a proxy's ``Basic``) is none."""
    if not settings.open_reads:
        _authorize(settings, request, credentials, write=False)


async def require_read(settings: SettingsDep, request: Request, credentials: Credentials) -> None:
    authorize_read(settings, request, credentials)


async def may_read(request: Request, settings: ServiceSettings) -> bool:
    """Whether ``authorize_read`` lets this request read, its header read by the routes'
    own ``HTTPBearer``: for the fast path, which answers only a caller the route would let
    read. False is not a refusal: the fast path hands the request on, and the route refuses
    it with its reason."""
    try:
        authorize_read(settings, request, await _bearer(request))
    except Problem:
        return False
    return True


WRITE: list[DependsParam] = [Depends(require_write)]
"""A route that changes a job, or hands out what admits a worker: the token, always."""
READ: list[DependsParam] = [Depends(require_read)]
"""A route that reads: the token, unless the service serves reads openly (--open-reads)."""


def _number(text: str) -> int | float:
    """A JSON number as JSON Schema reads it: ``5.0`` and ``5e3`` are integers."""
    value = float(text)
    return int(value) if value.is_integer() else value


def integral_numbers_as_integers(body: bytes) -> bytes:
    """The body with every integral number written as an integer, so that an integer
    field takes ``5.0`` as the OpenAPI schema's ``integer`` does (a float field takes an
    integer anyway). A body that is not JSON is kept, for its error."""
    try:
        value: Any = json.loads(body, parse_float=_number)
    except (ValueError, RecursionError):
        return body
    return json.dumps(value).encode()


async def strict_spec(request: Request) -> None:
    """The spec as JSON means it: ``false`` is not a number and ``"5"`` not an integer,
    though ``5.0`` is one, as in JSON Schema. (The config's own validation is lax, for
    ``--set`` on the command line.)"""
    try:
        body = integral_numbers_as_integers(await request.body())
        JobCreate.model_validate_json(body, strict=True)
    except ValidationError as exc:
        errors = [{**e, "loc": ("body", *e["loc"])} for e in exc.errors()]
        raise Problem(422, field_errors(errors)) from None


async def reject_unknown_query(request: Request) -> None:
    """A misspelt query parameter (``?statuss=failed``) is an error, not silently ignored;
    so is one given twice."""
    route = request.scope.get("route")
    known = {p.alias for p in getattr(getattr(route, "dependant", None), "query_params", [])}
    for dep in getattr(getattr(route, "dependant", None), "dependencies", []):
        known |= {p.alias for p in dep.query_params}
    unknown = sorted(set(request.query_params) - known)
    if unknown:
        raise Problem(422, f"query.{unknown[0]}: unknown query parameter")
    # Every query parameter here is one value: a repeated one (?task=a&task=b) would
    # otherwise mean its last value, silently.
    repeated = sorted({k for k in request.query_params if len(request.query_params.getlist(k)) > 1})
    if repeated:
        raise Problem(422, f"query.{repeated[0]}: given more than once; it takes one value")


ROUTE_CHECKS: list[DependsParam] = [Depends(reject_unknown_query)]
"""Every resource's own dependencies (its APIRouter's), solved before any route's."""
