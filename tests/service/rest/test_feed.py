"""``GET /events``, every job's changes as server-sent events, on a real server: every job
on connecting, a new one as it comes, and on a reconnection with ``Last-Event-ID`` only
what changed meanwhile."""

from __future__ import annotations

import json
import time
from typing import Any

import httpx
import pytest

from tests.service.live import ThreadServer, auth, tiny_spec


@pytest.fixture(scope="module")
def server(tmp_path_factory: pytest.TempPathFactory):
    # max_jobs 0: the jobs stay queued, and change only when the test changes them.
    with ThreadServer(tmp_path_factory.mktemp("feed"), max_jobs=0) as live:
        yield live


def read_events(
    server: ThreadServer, seconds: float, last_id: str = "", until_jobs: int = 0
) -> list[tuple[str, str, Any]]:
    """``(event, id, data)`` of the stream for ``seconds``, or until ``until_jobs`` job
    events came."""
    headers = {**auth(), **({"Last-Event-ID": last_id} if last_id else {})}
    events: list[tuple[str, str, Any]] = []
    deadline = time.monotonic() + seconds
    try:
        with httpx.stream("GET", f"{server.url}/events", headers=headers, timeout=seconds) as r:
            assert r.status_code == 200
            assert r.headers["content-type"].startswith("text/event-stream")
            _collect(r, events, deadline, until_jobs)
    except httpx.ReadTimeout:
        pass  # nothing more came within the time given
    return events


def _collect(
    response: httpx.Response, events: list[tuple[str, str, Any]], deadline: float, jobs: int
) -> None:
    fields: dict[str, str] = {}
    for line in response.iter_lines():
        if line.startswith(("event:", "id:", "data:")):
            name, _, value = line.partition(":")
            fields[name] = value.strip()
        elif not line and "event" in fields:
            events.append((fields["event"], fields.get("id", ""), json.loads(fields["data"])))
            fields = {}
            if jobs and sum(e[0] == "job" for e in events) >= jobs:
                return
        if time.monotonic() > deadline:
            return


def submit(server: ThreadServer, seed: int) -> str:
    with httpx.Client(base_url=server.url, headers=auth(), timeout=30) as client:
        answer = client.post("/jobs", json={**tiny_spec(seed=seed), "workers": 0})
    assert answer.status_code == 201, answer.text
    return str(answer.json()["id"])


def test_every_job_then_only_what_changed_since_the_last_event_id(server: ThreadServer) -> None:
    first, second = submit(server, 1), submit(server, 2)
    events = read_events(server, 20, until_jobs=2)
    assert events[0] == ("jobs", "", {"ids": [second, first], "total": 2})
    jobs = [e for e in events if e[0] == "job"]
    assert sorted(e[2]["id"] for e in jobs) == sorted([first, second])
    assert all(e[2]["status"] == "queued" and e[2]["spec"]["seed"] in (1, 2) for e in jobs)
    last_id = jobs[-1][1]

    # Nothing changed: a resumed stream lists the jobs and sends none of them again.
    quiet = read_events(server, 2.5, last_id)
    assert quiet == [("jobs", "", {"ids": [second, first], "total": 2})]

    # One job stopped and one submitted while away: those two, and only they, come back.
    with httpx.Client(base_url=server.url, headers=auth(), timeout=30) as client:
        assert client.post(f"/jobs/{first}/stop").json()["status"] == "stopped"
    third = submit(server, 3)
    resumed = read_events(server, 20, last_id, until_jobs=2)
    assert resumed[0] == ("jobs", "", {"ids": [third, second, first], "total": 3})
    changed = {e[2]["id"]: e[2]["status"] for e in resumed if e[0] == "job"}
    assert changed == {first: "stopped", third: "queued"}

    # An id of another life of the service (another boot): everything again.
    again = read_events(server, 20, "00000000-" + last_id.split("-")[1], until_jobs=3)
    assert sorted(e[2]["id"] for e in again if e[0] == "job") == sorted([first, second, third])


def test_a_malformed_last_event_id_is_refused_by_name(server: ThreadServer) -> None:
    answer = httpx.get(
        f"{server.url}/events", headers={**auth(), "Last-Event-ID": "null"}, timeout=10
    )
    assert answer.status_code == 422
    assert answer.json()["detail"] == "Last-Event-ID: must be an event id this stream sent"


def test_the_stream_needs_the_token(server: ThreadServer) -> None:
    assert httpx.get(f"{server.url}/events", timeout=10).status_code == 401
