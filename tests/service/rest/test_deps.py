"""The checks every route shares, on an app whose store is a stand-in (no lifespan runs):
unknown query parameters first, then the token, then the body; reads open with
--open-reads, writes never."""

from __future__ import annotations

from pathlib import Path

import pytest
from fastapi.testclient import TestClient

from service.rest import create_app
from service.settings import ServiceSettings

TOKEN = {"Authorization": "Bearer t"}
JOB = "/jobs/j0123456789ab"


class _NoJobs:
    def get(self, job_id: str) -> None:
        return None


def _client(tmp_path: Path, open_reads: bool = False) -> TestClient:
    settings = ServiceSettings.build(data_dir=tmp_path, token="t", open_reads=open_reads)
    app = create_app(settings)
    app.state.store = _NoJobs()
    app.state.runner = object()  # no route here gets as far as using it
    return TestClient(app)


def _detail(response) -> tuple[int, str]:
    assert response.headers["content-type"] == "application/problem+json"
    return response.status_code, response.json()["detail"]


def test_unknown_query_parameter_comes_before_the_token(tmp_path):
    client = _client(tmp_path)
    response = client.post("/jobs?statuss=failed", json={"steps": "5"})
    assert _detail(response) == (422, "query.statuss: unknown query parameter")


def test_the_token_comes_before_the_body(tmp_path):
    client = _client(tmp_path)
    missing = client.post("/jobs", json={"steps": "5"})
    assert missing.status_code == 401
    assert missing.headers["www-authenticate"] == "Bearer"
    wrong = client.post("/jobs", json={"steps": "5"}, headers={"Authorization": "Bearer x"})
    assert _detail(wrong) == (403, "Authorization: the bearer token is wrong")


def test_the_body_is_read_strictly_naming_the_field(tmp_path):
    client = _client(tmp_path)
    response = client.post("/jobs", json={"steps": "5"}, headers=TOKEN)
    assert _detail(response) == (422, "steps: Input should be a valid integer")
    response = client.post("/jobs", json={"stepz": 5}, headers=TOKEN)
    assert _detail(response) == (422, "stepz: unknown setting")


@pytest.mark.parametrize("open_reads", [False, True])
def test_reads_need_the_token_unless_open(tmp_path, open_reads):
    client = _client(tmp_path, open_reads)
    response = client.get(JOB)
    if open_reads:
        assert _detail(response) == (404, "job_id: no job 'j0123456789ab'")
    else:
        assert response.status_code == 401


def test_writes_need_the_token_even_with_open_reads(tmp_path):
    client = _client(tmp_path, open_reads=True)
    assert client.post(f"{JOB}/stop").status_code == 401
    assert client.get(f"{JOB}/worker-token").status_code == 401
    assert _detail(client.post(f"{JOB}/stop", headers=TOKEN)) == (
        404,
        "job_id: no job 'j0123456789ab'",
    )


def test_a_job_id_not_of_the_form_is_refused_naming_the_path(tmp_path):
    response = _client(tmp_path).get("/jobs/nope", headers=TOKEN)
    assert _detail(response) == (422, "path.job_id: String should match pattern '^j[0-9a-f]{12}$'")
