"""The dashboard's browser session: the bearer token exchanged once for a cookie.

``shepherd serve`` prints a login URL that carries the token (``/?token=...``, as Jupyter
does). The page that receives it sets a session cookie (HttpOnly, so no script reads it;
SameSite=Strict, so no other site's page sends it) and redirects to itself without the
token. The cookie's value is derived from the token by HMAC, so it is not the token, it
needs no server state, and it stops working when the token changes.

A write that comes with the cookie and no bearer token must also carry an ``Origin``
equal to the service's own: SameSite=Strict keeps other sites' requests from carrying
the cookie in browsers that honour it, and the Origin check covers the rest.
"""

from __future__ import annotations

import hashlib
import hmac
import secrets

from fastapi import Request, Response

from service.rest.errors import Problem
from service.settings import ServiceSettings

COOKIE = "shepherd_session"
_CONTEXT = b"shepherd dashboard session v1"


def session_value(settings: ServiceSettings) -> str:
    token = settings.token.get_secret_value().encode()
    return hmac.new(token, _CONTEXT, hashlib.sha256).hexdigest()


def token_is_right(settings: ServiceSettings, given: str) -> bool:
    token = settings.token.get_secret_value().encode()
    return secrets.compare_digest(given.encode(), token)


def has_session(request: Request, settings: ServiceSettings) -> bool:
    """Whether the request carries this service's session cookie."""
    cookie = request.cookies.get(COOKIE)
    return cookie is not None and secrets.compare_digest(
        cookie.encode(), session_value(settings).encode()
    )


def set_session(response: Response, request: Request, settings: ServiceSettings) -> None:
    response.set_cookie(
        COOKIE,
        session_value(settings),
        httponly=True,
        samesite="strict",
        secure=request.url.scheme == "https",
        path="/",
    )


def check_same_origin(request: Request) -> None:
    """A write made with the session cookie must come from the dashboard's own pages."""
    origin = request.headers.get("origin")
    own = f"{request.url.scheme}://{request.headers.get('host', '')}"
    if origin != own:
        raise Problem(
            403,
            f"Origin: a write with the dashboard's session must come from {own} "
            f"(got {origin or 'none'}); other clients send 'Authorization: Bearer TOKEN'",
        )
