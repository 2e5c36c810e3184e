"""Every error is a problem body: a route's ``Problem``, a validation error, and
Starlette's own 404 and 405 (whose ``Allow`` header is kept)."""

from __future__ import annotations

from fastapi.testclient import TestClient

from service.rest import create_app
from service.rest.errors import field_errors
from service.settings import ServiceSettings


def test_field_errors_name_the_spec_fields_as_the_cli_does():
    errors = [
        {"loc": ("body", "td3", "gamma"), "msg": "Value error, must be below 1", "type": "v"},
        {
            "loc": ("body", "stepz"),
            "msg": "Extra inputs are not permitted",
            "type": "extra_forbidden",
        },
        {"loc": ("query", "limit"), "msg": "too small", "type": "v"},
        {"loc": ("body",), "msg": "Field required", "type": "missing"},
    ]
    assert field_errors(errors) == (
        "td3.gamma: must be below 1; stepz: unknown setting; query.limit: too small; "
        "body: Field required"
    )


def _client(tmp_path) -> TestClient:
    return TestClient(create_app(ServiceSettings.build(data_dir=tmp_path, token="t")))


def test_an_unknown_path_is_a_problem(tmp_path):
    response = _client(tmp_path).get("/nothing")
    assert response.status_code == 404
    assert response.headers["content-type"] == "application/problem+json"
    assert response.json() == {
        "type": "about:blank",
        "title": "Not Found",
        "status": 404,
        "detail": "Not Found",
    }


def test_a_wrong_method_is_a_problem_that_says_what_is_allowed(tmp_path):
    client = _client(tmp_path)
    response = client.put("/jobs")
    assert response.status_code == 405
    # Every method of the path, not only the first route's: /jobs is two routes.
    assert response.headers["allow"] == "GET, POST"
    assert response.json()["title"] == "Method Not Allowed"
    assert client.options("/jobs").headers["allow"] == "GET, POST"
    assert client.options("/jobs/j0123456789ab").headers["allow"] == "DELETE, GET"
    assert client.patch("/jobs/j0123456789ab/stop").headers["allow"] == "POST"
    assert client.post("/healthz").headers["allow"] == "GET"
