"""The dashboard's login: the token in the URL becomes a session cookie, the cookie reads
and writes (from the service's own origin only), and nothing shows without it. Bearer
tokens are untouched."""

from __future__ import annotations

from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path

import httpx
import pytest

from service.rest.session import COOKIE
from tests.service.live import TOKEN, ThreadServer, auth, tiny_spec


@pytest.fixture(scope="module")
def server(tmp_path_factory: pytest.TempPathFactory) -> Iterator[ThreadServer]:
    with ThreadServer(tmp_path_factory.mktemp("dash") / "data", max_jobs=0) as s:
        yield s


@contextmanager
def _session(server: ThreadServer) -> Iterator[httpx.Client]:
    with httpx.Client(base_url=server.url, timeout=30.0) as browser:
        login = browser.get(f"/?token={TOKEN}")
        assert login.status_code == 303 and login.headers["location"] == "/"
        cookie = login.headers["set-cookie"]
        assert "HttpOnly" in cookie and "SameSite=strict" in cookie and TOKEN not in cookie
        assert login.headers["referrer-policy"] == "no-referrer"
        yield browser


def test_login_url_sets_a_session_that_reads(server: ThreadServer) -> None:
    job = server.client().post("/jobs", json=tiny_spec()).json()
    with _session(server) as browser:
        page = browser.get("/")
        assert page.status_code == 200 and "jobs.js" in page.text
        assert browser.get("/jobs").json()["items"][0]["id"] == job["id"]
        assert browser.get(f"/job/{job['id']}").status_code == 200
        assert browser.get(f"/jobs/{job['id']}/log").status_code == 200


@pytest.mark.parametrize("query", ["", "?token=wrong"])
def test_no_or_wrong_token_gets_the_login_page_and_no_data(
    server: ThreadServer, query: str
) -> None:
    job = server.client().post("/jobs", json=tiny_spec()).json()
    with httpx.Client(base_url=server.url, timeout=30.0) as browser:
        for path in ("/", f"/job/{job['id']}"):
            page = browser.get(path + query)
            assert page.status_code == 401 and "Log in" in page.text
            assert job["id"] not in page.text and COOKIE not in page.headers.get("set-cookie", "")
        assert browser.get("/jobs").status_code == 401
        browser.cookies.set(COOKIE, "forged")
        assert browser.get("/jobs").status_code == 401
        assert browser.get("/").status_code == 401


def test_a_write_with_the_session_needs_the_services_origin(server: ThreadServer) -> None:
    job = server.client().post("/jobs", json=tiny_spec()).json()
    with _session(server) as browser:
        for origin in (None, "http://evil.example"):
            headers = {"Origin": origin} if origin else {}
            refused = browser.post(f"/jobs/{job['id']}/stop", headers=headers)
            assert refused.status_code == 403 and refused.json()["detail"].startswith("Origin:")
        assert browser.get(f"/jobs/{job['id']}").json()["status"] == "queued"
        done = browser.post(f"/jobs/{job['id']}/stop", headers={"Origin": server.url})
        assert done.status_code == 200 and done.json()["status"] == "stopped"


def test_bearer_tokens_work_as_before(server: ThreadServer) -> None:
    with httpx.Client(base_url=server.url, timeout=30.0) as plain:
        assert plain.get("/jobs").status_code == 401
        assert plain.get("/jobs", headers=auth("wrong")).status_code == 403
        assert plain.get("/jobs", headers=auth()).status_code == 200
        # A bearer client needs no Origin; a wrong bearer is not rescued by a cookie.
        job = plain.post("/jobs", json=tiny_spec(), headers=auth()).json()
        assert plain.post(f"/jobs/{job['id']}/stop", headers=auth()).status_code == 200


def test_log_tail_starts_at_a_whole_line(tmp_path: Path) -> None:
    from service.rest.routes.logs import tail

    log = tmp_path / "j.log"
    assert tail(log, 10) == ""
    log.write_text("first line\nsecond\nthird\n")
    assert tail(log, 100) == "first line\nsecond\nthird\n"
    assert tail(log, 12) == "third\n"


def test_static_assets_are_served(server: ThreadServer) -> None:
    with httpx.Client(base_url=server.url, timeout=30.0) as plain:
        for name in ("common.js", "chart.js", "jobs.js", "job.js", "style.css"):
            assert plain.get(f"/static/{name}").status_code == 200, name


def test_open_reads_opens_the_pages_but_not_the_writes(tmp_path: Path) -> None:
    with ThreadServer(tmp_path / "data", max_jobs=0, open_reads=True) as server:
        job = server.client().post("/jobs", json=tiny_spec()).json()
        with httpx.Client(base_url=server.url, timeout=30.0) as browser:
            assert browser.get("/").status_code == 200
            assert browser.get(f"/job/{job['id']}").status_code == 200
            assert browser.get("/jobs").json()["total"] == 1
            stop = browser.post(f"/jobs/{job['id']}/stop", headers={"Origin": server.url})
            assert stop.status_code == 401


def test_logout_drops_the_session_from_the_services_origin_only(server: ThreadServer) -> None:
    with _session(server) as browser:
        assert browser.post("/logout", headers={"Origin": "http://evil.example"}).status_code == 403
        assert browser.get("/jobs").status_code == 200
        out = browser.post("/logout", headers={"Origin": server.url})
        assert out.status_code == 204 and f'{COOKIE}=""' in out.headers["set-cookie"]
        assert browser.get("/jobs").status_code == 401
        assert browser.get("/").status_code == 401
