"""The dashboard's pages: the jobs table, a job's page, and the login page.

A page is plain HTML from ``service/rest/static/``; its scripts read the REST API with
the session cookie. The login URL ``/?token=...`` (any page takes ``token``) sets the
cookie and redirects to the same page without the token; a missing or wrong token gets
the login page (401), which shows no data. With ``--open-reads`` the pages are open.
``POST /logout`` drops the cookie.
"""

from __future__ import annotations

from functools import cache
from importlib import resources

from fastapi import APIRouter, Request, Response
from fastapi.responses import HTMLResponse, RedirectResponse

from service.rest.deps import JobId, SettingsDep
from service.rest.session import (
    COOKIE,
    check_same_origin,
    has_session,
    set_session,
    token_is_right,
)
from service.settings import ServiceSettings

routes = APIRouter(include_in_schema=False)

_HEADERS = {
    "Cache-Control": "no-store",
    # The token may be in the address; no request from the page may carry it along.
    "Referrer-Policy": "no-referrer",
    "Content-Security-Policy": "default-src 'self'; img-src 'self' data:; "
    "frame-ancestors 'none'; form-action 'self'",
    "X-Content-Type-Options": "nosniff",
}


@cache
def _html(name: str) -> str:
    return (resources.files("service.rest") / "static" / name).read_text(encoding="utf-8")


def _page(request: Request, settings: ServiceSettings, name: str) -> Response:
    token = request.query_params.get("token")
    if token is not None:
        if not token_is_right(settings, token):
            return _login(401, "That token is not this service's token.")
        redirect = RedirectResponse(request.url.path, status_code=303, headers=_HEADERS)
        set_session(redirect, request, settings)
        return redirect
    if settings.open_reads or has_session(request, settings):
        return HTMLResponse(_html(name), headers=_HEADERS)
    return _login(401, "")


def _login(status: int, message: str) -> Response:
    body = _html("login.html").replace("{{message}}", message)
    return HTMLResponse(body, status_code=status, headers=_HEADERS)


@routes.get("/", response_class=HTMLResponse)
def jobs_page(request: Request, settings: SettingsDep) -> Response:
    return _page(request, settings, "jobs.html")


@routes.get("/job/{job_id}", response_class=HTMLResponse)
def job_page(job_id: JobId, request: Request, settings: SettingsDep) -> Response:
    return _page(request, settings, "job.html")


@routes.get("/compare", response_class=HTMLResponse)
def compare_page(request: Request, settings: SettingsDep) -> Response:
    return _page(request, settings, "compare.html")


@routes.post("/logout", status_code=204)
def logout(request: Request) -> Response:
    """Ends the browser's session (its cookie); only the dashboard's own page may ask."""
    check_same_origin(request)
    response = Response(status_code=204, headers={"Cache-Control": "no-store"})
    response.delete_cookie(COOKIE, path="/", httponly=True, samesite="strict")
    return response
