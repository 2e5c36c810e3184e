"""Error answers: ``application/problem+json`` (RFC 9457) whose ``detail`` names the field
at fault, as ``shepherd train`` does on the command line.

A route raises ``Problem``; the handlers that ``add_problem_handlers`` installs turn it,
FastAPI's validation errors and Starlette's HTTP errors (404 of an unknown path, 405)
into the same body.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

from fastapi import FastAPI, Request, Response
from fastapi.exceptions import RequestValidationError
from fastapi.responses import JSONResponse
from pydantic import BaseModel
from starlette.exceptions import HTTPException as StarletteHTTPException
from starlette.routing import Match

PROBLEM = "application/problem+json"

_TITLES = {
    400: "Bad Request",
    401: "Unauthorized",
    403: "Forbidden",
    404: "Not Found",
    405: "Method Not Allowed",
    409: "Conflict",
    422: "Unprocessable Content",
}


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


PROBLEMS: dict[int | str, dict[str, Any]] = {
    code: {"model": ProblemBody, "content": {PROBLEM: {}}, "description": what}
    for code, what in [
        (401, "No bearer token"),
        (403, "Wrong bearer token"),
        (404, "No such job"),
        (409, "Conflict with the job's state"),
        (422, "Invalid request; the detail names the field"),
    ]
}
"""The error answers a route may give, for its OpenAPI ``responses``."""


def problem_response(status: int, detail: str, headers: dict[str, str] | None = None) -> Response:
    body = ProblemBody(title=_TITLES.get(status, "Error"), status=status, detail=detail)
    return JSONResponse(body.model_dump(), status_code=status, media_type=PROBLEM, headers=headers)


def field_errors(errors: Sequence[Any]) -> str:
    """Pydantic's errors as one line, ``field.path: message; ...``, the body's fields named
    as the spec names them."""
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


async def _on_problem(_: Request, exc: Exception) -> Response:
    assert isinstance(exc, Problem)
    return problem_response(exc.status, exc.detail, exc.headers)


async def _on_invalid(_: Request, exc: Exception) -> Response:
    assert isinstance(exc, RequestValidationError)
    return problem_response(422, field_errors(exc.errors()))


async def _on_http(request: Request, exc: Exception) -> Response:
    assert isinstance(exc, StarletteHTTPException)
    headers = dict(exc.headers or {})
    if exc.status_code == 405:
        allowed = allowed_methods(request)
        if allowed:
            headers["Allow"] = ", ".join(allowed)
    return problem_response(exc.status_code, str(exc.detail), headers)


_METHODS = ("DELETE", "GET", "HEAD", "OPTIONS", "PATCH", "POST", "PUT")


def allowed_methods(request: Request) -> list[str]:
    """Every method some route takes at this path. Starlette's 405 names only the first
    route whose path matches, and ``/jobs`` is two routes (``GET`` and ``POST``)."""
    routes = request.app.router.routes
    return [
        method
        for method in _METHODS
        if any(r.matches({**request.scope, "method": method})[0] is Match.FULL for r in routes)
    ]


def add_problem_handlers(app: FastAPI) -> None:
    """Every error the app answers becomes a problem body."""
    app.add_exception_handler(Problem, _on_problem)
    app.add_exception_handler(RequestValidationError, _on_invalid)
    app.add_exception_handler(StarletteHTTPException, _on_http)
