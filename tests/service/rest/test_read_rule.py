"""One read rule (``deps.authorize_read``): every read route of the app, and the fast path
of ``GET /jobs/{id}`` in front of the routing, let the same callers read and refuse the
same others, on a real server with a real SQLite store, with and without ``--open-reads``.

The read routes are found in the app's own routes (those that depend on
``deps.require_read``), so a new one is driven without being named here; every other GET
route must be named here as what it is, so that one added without the check fails."""

from __future__ import annotations

from collections.abc import Callable, Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import httpx
import pytest
from fastapi import FastAPI
from fastapi.routing import iter_route_contexts
from starlette.routing import Mount
from starlette.types import Message, Scope, Send

from service.rest import create_app
from service.rest.deps import require_read, require_write
from service.rest.fastpath import CachedJobReads
from service.rest.session import COOKIE
from service.settings import ServiceSettings
from tests.service.live import TOKEN, ThreadServer, tiny_spec

FAST_PATH_ROUTE = "/jobs/{job_id}"
"""The read route that ``fastpath.CachedJobReads`` answers in front of the routing."""
WRITE_GUARDED_GETS = {"/jobs/{job_id}/worker-token"}
"""GETs that hand out what admits a worker: the write rule's, which open reads do not open."""
PAGES = {"/", "/job/{job_id}", "/compare"}
"""The dashboard's pages: HTML that shows no data (their login: test_dashboard_auth)."""
PUBLIC = {"/openapi.json", "/docs", "/docs/oauth2-redirect", "/redoc", "/healthz"}
"""What anyone may GET: the API's description, and the service's health."""
MOUNTS = {"/static"}
"""The dashboard's scripts and style sheet: files of the package, open to anyone."""

SESSION = object()
"""Stands for the session cookie's value, which only the login gives."""


@dataclass(frozen=True)
class Caller:
    """A way of asking, and what a service without ``--open-reads`` answers it: the status
    it is refused with by the read rule and by the write rule, None where it is let in."""

    authorization: str | None
    cookie: str | object | None
    read_refusal: int | None
    write_refusal: int | None


CALLERS = {
    "no token": Caller(None, None, 401, 401),
    "wrong token": Caller(f"Bearer not-{TOKEN}", None, 403, 403),
    "right token": Caller(f"Bearer {TOKEN}", None, None, None),
    # A write with the session must also come from the service's origin, which these lack.
    "session": Caller(None, SESSION, None, 403),
    "forged session": Caller(None, "forged", 401, 401),
    "wrong token beside the session": Caller(f"Bearer not-{TOKEN}", SESSION, 403, 403),
    # The two cases where the fast path's own copy of the rule once said no and handed the
    # request on to the route, which let it read: now both ask one rule, and agree.
    "session beside a proxy's Basic": Caller("Basic dXNlcjpwYXNz", SESSION, None, 403),
    "right token after two spaces": Caller(f"Bearer  {TOKEN}", None, None, None),
}


def _depends_on(dependant: Any, check: Callable[..., Any]) -> bool:
    return any(d.call is check or _depends_on(d, check) for d in dependant.dependencies)


def get_routes(app: FastAPI) -> dict[str, set[str]]:
    """The app's GET paths by what guards them, and its mounts."""
    kinds: dict[str, set[str]] = {"read": set(), "write": set(), "unguarded": set(), "mount": set()}
    for route in iter_route_contexts(app.routes):
        path = route.path or ""
        if isinstance(route.original_route, Mount):
            kinds["mount"].add(path)
            continue
        if "GET" not in (route.methods or ()):
            continue
        dependant = getattr(route, "dependant", None)
        if dependant is not None and _depends_on(dependant, require_read):
            kinds["read"].add(path)
        elif dependant is not None and _depends_on(dependant, require_write):
            kinds["write"].add(path)
        else:
            kinds["unguarded"].add(path)
    return kinds


@dataclass
class Service:
    """A running service with one queued job, and a browser's session from its login."""

    live: ThreadServer
    job_id: str
    session: str
    http: httpx.Client
    """Carries no credentials of its own: each request brings its caller's."""

    @property
    def open_reads(self) -> bool:
        return self.live.settings.open_reads

    def routes(self) -> dict[str, set[str]]:
        app = self.live.server.config.app
        assert isinstance(app, FastAPI)
        return get_routes(app)

    def get(self, route: str, caller: Caller) -> httpx.Response:
        """The route's answer to the caller; a stream of events is left unread past its
        head, which is all the rule decides."""
        headers: dict[str, str] = {}
        if caller.authorization is not None:
            headers["Authorization"] = caller.authorization
        if caller.cookie is not None:
            value = self.session if caller.cookie is SESSION else caller.cookie
            headers["Cookie"] = f"{COOKIE}={value}"
        with self.http.stream("GET", route.format(job_id=self.job_id), headers=headers) as got:
            if not got.headers.get("content-type", "").startswith("text/event-stream"):
                got.read()
        return got


@pytest.fixture(scope="module", params=[False, True], ids=["token", "open-reads"])
def service(
    request: pytest.FixtureRequest, tmp_path_factory: pytest.TempPathFactory
) -> Iterator[Service]:
    data_dir = tmp_path_factory.mktemp("read-rule") / "data"
    # No job process starts (max_jobs=0): a queued job in the store is all a read needs.
    with ThreadServer(data_dir, max_jobs=0, open_reads=request.param) as live:
        with live.client() as writer:
            job = writer.post("/jobs", json={**tiny_spec(), "workers": 0})
            assert job.status_code == 201, job.text
        # As a browser logs in: the URL that `shepherd serve` prints, then its cookie.
        with httpx.Client(base_url=live.url, timeout=30.0) as browser:
            login = browser.get(f"/?token={TOKEN}")
            assert login.status_code == 303, login.text
            session = browser.cookies[COOKIE]
        with httpx.Client(base_url=live.url, timeout=30.0) as http:
            yield Service(live, job.json()["id"], session, http)


def _expected_refusal(service: Service, caller: Caller) -> int | None:
    # Open reads look at no header: even a wrong token reads, as require_read always let it.
    return None if service.open_reads else caller.read_refusal


def _refusal(answer: httpx.Response) -> int | None:
    """The status a refusal by the rule has, else None (the caller was let in)."""
    if answer.status_code in (401, 403):
        assert answer.headers["content-type"] == "application/problem+json"
        assert answer.json()["detail"].startswith(("Authorization:", "Origin:")), answer.text
        if answer.status_code == 401:
            assert answer.headers["www-authenticate"] == "Bearer"
        return answer.status_code
    assert answer.status_code < 500, answer.text
    return None


def test_every_get_route_is_a_read_route_or_named_here(tmp_path: Path) -> None:
    kinds = get_routes(create_app(ServiceSettings(data_dir=tmp_path, token=TOKEN)))
    assert kinds["write"] == WRITE_GUARDED_GETS
    assert kinds["unguarded"] == PAGES | PUBLIC
    assert kinds["mount"] == MOUNTS
    assert FAST_PATH_ROUTE in kinds["read"]
    assert {"/jobs", "/jobs/{job_id}/metrics", "/events", "/workers"} <= kinds["read"]


def test_every_read_route_lets_in_and_refuses_whom_the_rule_says(service: Service) -> None:
    reads = sorted(service.routes()["read"])
    answers = {(r, name): service.get(r, c) for r in reads for name, c in CALLERS.items()}
    got = {key: _refusal(answer) for key, answer in answers.items()}
    want = {(r, name): _expected_refusal(service, c) for r in reads for name, c in CALLERS.items()}
    assert got == want
    # Whoever is let in gets the same answer from a route (a 409 of a job with no plot is
    # every reader's): the rule decides whether a caller reads, never what it reads.
    for route in reads:
        let_in = {answers[route, name].status_code for name in CALLERS if got[route, name] is None}
        assert len(let_in) == 1, (route, let_in)


def test_gets_guarded_as_writes_take_the_token_even_with_open_reads(service: Service) -> None:
    guarded = sorted(service.routes()["write"])
    got = {(r, name): _refusal(service.get(r, c)) for r in guarded for name, c in CALLERS.items()}
    assert got == {(r, name): c.write_refusal for r in guarded for name, c in CALLERS.items()}


@dataclass
class FastPathWatch:
    """What the fast path did with each ``GET /jobs/{id}``, and a switch that takes it out,
    so that the route alone answers the same request."""

    enabled: bool = True
    served: list[bool] = field(default_factory=list)


@pytest.fixture
def fast_path(monkeypatch: pytest.MonkeyPatch) -> FastPathWatch:
    watch = FastPathWatch()
    answer = CachedJobReads._answer

    async def watched(self: CachedJobReads, scope: Scope, send: Send, job_id: str) -> bool:
        # Noted before the answer leaves (the server runs in another thread): the test reads
        # the note once it has the answer.
        async def send_noted(message: Message) -> None:
            if message["type"] == "http.response.start":
                watch.served.append(True)
            await send(message)

        if watch.enabled and await answer(self, scope, send_noted, job_id):
            return True
        watch.served.append(False)
        return False

    monkeypatch.setattr(CachedJobReads, "_answer", watched)
    return watch


def test_the_fast_path_serves_exactly_whom_the_route_lets_read(
    service: Service, fast_path: FastPathWatch
) -> None:
    for name, caller in CALLERS.items():
        expected = _expected_refusal(service, caller)
        fast_path.enabled, fast_path.served = True, []
        fast = service.get(FAST_PATH_ROUTE, caller)
        assert fast_path.served == [expected is None], name
        fast_path.enabled = False
        by_route = service.get(FAST_PATH_ROUTE, caller)
        assert _refusal(by_route) == expected, name
        # Served or handed on, the caller gets the route's answer, byte for byte.
        assert (fast.status_code, fast.content) == (by_route.status_code, by_route.content), name
