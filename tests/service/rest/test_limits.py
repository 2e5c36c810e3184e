"""What the service takes, on a real server (max_jobs 0: jobs are stored, never trained):
its caps refuse a spec over them by name and store nothing, and the OpenAPI schema says
what the server checks (a spec it allows is accepted, one it forbids refused as before)."""

import pytest

from service.settings import ServiceSettings, default_workers_per_job
from tests.service.live import ThreadServer, tiny_spec

PROBLEM = "application/problem+json"


@pytest.fixture(scope="module")
def server(tmp_path_factory):
    with ThreadServer(
        tmp_path_factory.mktemp("limits"), max_jobs=0, max_workers_per_job=3, max_layer_width=64
    ) as live:
        yield live


def _refused(server, body, detail):
    http = server.client()
    before = http.get("/jobs").json()["total"]
    answer = http.post("/jobs", json=body)
    assert answer.status_code == 422 and answer.headers["content-type"] == PROBLEM
    assert answer.json()["detail"] == detail
    assert http.get("/jobs").json()["total"] == before


def _schema(server):
    return server.client().get("/openapi.json").json()["components"]["schemas"]


@pytest.mark.parametrize(
    ("override", "detail"),
    [
        (
            {"workers": 4},
            "workers: 4 is over this service's cap of 3 (setting max_workers_per_job)",
        ),
        (
            {"td3": {"hidden": [64, 65]}},
            "td3.hidden: a width of 65 is over this service's cap of 64 per layer "
            "(setting max_layer_width)",
        ),
        (
            {"td3": {"hidden": [8] * 9}},
            "td3.hidden: 9 layers is over this service's cap of 8 layers "
            "(setting max_hidden_layers)",
        ),
        (
            {"td3": {"batch_size": 4097}},
            "td3.batch_size: 4097 is over this service's cap of 4096 (setting max_batch_size)",
        ),
        (
            {"replay": {"capacity": 10_000_001}},
            "replay.capacity: 10000001 is over this service's cap of 10000000 "
            "(setting max_replay_capacity)",
        ),
    ],
)
def test_a_spec_over_a_cap_is_refused_naming_it_and_stores_nothing(server, override, detail):
    body = tiny_spec()
    for section, value in override.items():
        body[section] = {**body[section], **value} if isinstance(value, dict) else value
    _refused(server, body, detail)


def test_what_the_caps_allow_is_accepted_and_the_schema_says_the_caps(server):
    http = server.client()
    spec = tiny_spec()
    spec["td3"] = {**spec["td3"], "hidden": [64] * 8, "batch_size": 4096}
    answer = http.post("/jobs", json={**spec, "workers": 3})
    assert answer.status_code == 201, answer.text
    assert answer.json()["workers"] == 3 and answer.json()["spec"]["td3"]["hidden"] == [64] * 8
    schemas = _schema(server)
    workers = schemas["JobCreate"]["properties"]["workers"]["anyOf"][0]
    assert (workers["minimum"], workers["maximum"]) == (0, 3)
    hidden = schemas["TD3Config"]["properties"]["hidden"]
    assert hidden["items"] == {"type": "integer", "minimum": 1, "maximum": 64}
    assert (hidden["minItems"], hidden["maxItems"]) == (1, 8)
    assert schemas["TD3Config"]["properties"]["batch_size"]["maximum"] == 4096
    assert schemas["ReplayConfig"]["properties"]["capacity"]["maximum"] == 10_000_000


def test_the_default_caps_come_from_the_core_count_and_take_the_readmes_jobs(tmp_path):
    settings = ServiceSettings.build(data_dir=tmp_path, token="t")
    assert settings.max_workers_per_job == default_workers_per_job() >= 2
    with pytest.raises(ValueError, match="workers: 5 is over max_workers_per_job \\(4\\)"):
        ServiceSettings.build(data_dir=tmp_path, token="t", workers=5, max_workers_per_job=4)


def test_layer_widths_are_positive_in_the_schema_and_refused_as_before(server):
    assert _schema(server)["TD3Config"]["properties"]["hidden"]["items"]["minimum"] == 1
    spec = tiny_spec()
    spec["td3"] = {**spec["td3"], "hidden": [0]}
    _refused(server, spec, "td3: hidden: every layer width must be positive")
    spec["td3"] = {**spec["td3"], "hidden": [1]}
    assert server.client().post("/jobs", json=spec).status_code == 201


def test_an_integral_number_is_an_integer_as_in_the_schema_and_a_fraction_is_not(server):
    http = server.client()
    spec = tiny_spec(seed=7)
    spec["guidance"] = {**spec["guidance"], "qg_collect_steps": 58340.0}
    spec["steps"] = 2e2
    answer = http.post("/jobs", json=spec)
    assert answer.status_code == 201, answer.text
    shown = answer.json()["spec"]
    assert (shown["guidance"]["qg_collect_steps"], shown["steps"]) == (58340, 200)
    assert isinstance(shown["steps"], int)
    spec["steps"] = 200.5
    before = http.get("/jobs").json()["total"]
    refused = http.post("/jobs", json=spec)
    assert refused.status_code == 422
    assert refused.json()["detail"].startswith("steps: Input should be a valid integer")
    # Still typed: a string or a boolean is no number.
    for wrong in ("200", True):
        spec["steps"] = wrong
        assert http.post("/jobs", json=spec).status_code == 422
    assert http.get("/jobs").json()["total"] == before


def test_last_event_id_is_a_row_number_in_the_schema_and_refused_as_before(server):
    http = server.client()
    job = http.post("/jobs", json=tiny_spec(seed=8)).json()
    operation = http.get("/openapi.json").json()["paths"]["/jobs/{job_id}/events"]["get"]
    header = next(p for p in operation["parameters"] if p["name"] == "Last-Event-ID")
    assert header["schema"]["type"] == "string" and header["schema"]["pattern"]
    for bad in ("null", "-1", "2.5", "1" * 19):
        answer = http.get(f"/jobs/{job['id']}/events", headers={"Last-Event-ID": bad})
        assert answer.status_code == 422, bad
        assert answer.json()["detail"] == "Last-Event-ID: must be an event id this stream sent"
    # A queued job's stream stays open: what is accepted answers 200 and starts streaming.
    for good in ("", "0", "12"):
        with http.stream(
            "GET", f"/jobs/{job['id']}/events", headers={"Last-Event-ID": good}
        ) as stream:
            assert stream.status_code == 200, good
