"""A job's answer is made once per change (``public.JobViews``, ``store.JobStore.get``) and
served in front of the routing (``fastpath``): on a real server with a real SQLite file,
every change of the job shows at once, and the fast path serves only whom the route would."""

import json

import pytest

from service.rest.session import COOKIE, session_value
from tests.service.live import TOKEN, ThreadServer, tiny_spec

PROBLEM = "application/problem+json"


@pytest.fixture(scope="module")
def server(tmp_path_factory):
    with ThreadServer(tmp_path_factory.mktemp("views"), max_jobs=0) as live:
        yield live


def _append_rows(server, job_id, *steps):
    path = server.settings.data_dir / "runs" / job_id / "metrics.jsonl"
    path.parent.mkdir(parents=True, exist_ok=True)
    with path.open("a") as f:
        for step in steps:
            row = {"kind": "train", "env_steps": step, "wall_time": step / 100.0, "bc_loss": 0.5}
            f.write(json.dumps(row) + "\n")


def test_every_change_of_a_job_shows_at_once(server):
    http = server.client()
    job = http.post("/jobs", json=tiny_spec()).json()
    path = f"/jobs/{job['id']}"
    first = http.get(path).json()
    assert first["status"] == "queued" and first["progress"]["env_steps"] == 0
    assert http.get(path).json() == first  # asked again, nothing changed: the same

    # Its metrics file grows: the progress follows.
    _append_rows(server, job["id"], 100)
    assert http.get(path).json()["progress"]["env_steps"] == 100
    _append_rows(server, job["id"], 200)
    moved = http.get(path).json()["progress"]
    assert (moved["env_steps"], moved["fraction"], moved["bc_loss"]) == (200, 1.0, 0.5)

    # Its row in the store changes: the status follows, on both reads.
    assert http.post(f"{path}/stop").json()["status"] == "stopped"
    assert http.get(path).json()["status"] == "stopped"
    assert http.get("/jobs").json()["items"][0]["status"] == "stopped"
    assert http.post(f"{path}/resume").json()["status"] == "queued"
    again = http.get(path).json()
    assert again["status"] == "queued" and again["progress"]["env_steps"] == 200
    http.post(f"{path}/stop")
    assert http.delete(path).status_code == 204
    gone = http.get(path)
    assert gone.status_code == 404 and gone.json()["detail"] == f"job_id: no job '{job['id']}'"


def test_the_fast_answer_is_the_routes_and_only_for_whom_the_route_serves(server):
    http = server.client()
    job = http.post("/jobs", json=tiny_spec(seed=1)).json()
    path = f"/jobs/{job['id']}"
    fast = http.get(path)
    assert fast.status_code == 200 and fast.headers["content-type"] == "application/json"
    listed = http.get("/jobs").json()["items"]
    assert fast.json() == next(j for j in listed if j["id"] == job["id"])

    no_token = server.client(token=None).get(path)
    assert no_token.status_code == 401 and no_token.headers["content-type"] == PROBLEM
    assert no_token.headers["www-authenticate"] == "Bearer"
    assert server.client(token="not-" + TOKEN).get(path).status_code == 403
    # A wrong bearer token is refused even with the session cookie beside it, as before.
    with server.client(token="not-" + TOKEN) as wrong:
        wrong.cookies.set(COOKIE, session_value(server.settings))
        assert wrong.get(path).status_code == 403
    with server.client(token=None) as browser:
        browser.cookies.set(COOKIE, session_value(server.settings))
        assert browser.get(path).json() == fast.json()
        browser.cookies.set(COOKIE, "forged")
        assert browser.get(path).status_code == 401
    unknown = http.get(f"{path}?statuss=1").json()["detail"]
    assert unknown == "query.statuss: unknown query parameter"
    assert http.get("/jobs/j00000000000g").status_code == 422
    assert http.get("/jobs/j000000000000").status_code == 404
    assert http.head(path).status_code == 405  # as the route answers it


def test_open_reads_are_served_without_the_token(tmp_path):
    with ThreadServer(tmp_path, max_jobs=0, open_reads=True) as live:
        job = live.client().post("/jobs", json=tiny_spec()).json()
        answer = live.client(token=None).get(f"/jobs/{job['id']}")
        assert answer.status_code == 200 and answer.json()["id"] == job["id"]
