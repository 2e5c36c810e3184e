"""Schemathesis against the service's own OpenAPI spec, on a real server, with every check
of each response: whatever it is sent, it answers without a server error, data outside
the schema is rejected and data inside it accepted, and its answers (status, headers,
bodies, ``Allow``) are the documented ones. ``test_schemathesis_cli.py`` runs the CLI's
phases too (coverage and stateful)."""

from typing import Any

import pytest
import schemathesis
import torch
from hypothesis import HealthCheck, settings

from service.rest import create_app
from service.settings import ServiceSettings
from tests.service.live import ThreadServer, auth
from tests.service.rest.spec_gaps import within_known_gaps


@pytest.fixture(scope="module", autouse=True)
def subnormal_floats():
    # A Learner built earlier in this process flushes denormals (agent/learner.py), and
    # hypothesis cannot generate floats then. The setting is the process's; every Learner
    # sets it again, so it need not be restored.
    torch.set_flush_denormal(False)


@pytest.fixture(scope="module")
def server(tmp_path_factory):
    # max_jobs 0: generated specs that are valid are stored as jobs but never trained.
    with ThreadServer(tmp_path_factory.mktemp("fuzz"), max_jobs=0) as live:
        yield live


def _spec():
    # The spec the server serves, built without serving (the app's factory opens nothing);
    # schemathesis' lazy fixture loader does not run under this pytest.
    settings_ = ServiceSettings.build(data_dir="unused", token="unused", max_jobs=0)
    return create_app(settings_).openapi()


schema = schemathesis.openapi.from_dict(_spec())


def _check(case: Any, server: ThreadServer) -> None:
    if case.path.endswith("/events"):
        # A stream that ends only with its job; its status and content type are checked
        # on a finished job in test_api.py.
        return
    body = case.body if isinstance(case.body, dict) else {}
    if body and within_known_gaps(body) is None:
        return
    case.call_and_validate(base_url=server.url, headers=auth())  # every check


# Derandomized: the same cases on every run, so that CI fails for a change, not for a draw;
# the slow schemathesis CLI test (test_schemathesis_cli.py) draws new ones.
@schema.parametrize()
@settings(max_examples=20, deadline=None, suppress_health_check=list(HealthCheck), derandomize=True)
def test_every_check_passes(case, server):
    _check(case, server)


@schema.include(path="/jobs", method="POST").parametrize()
@settings(
    max_examples=150, deadline=None, suppress_health_check=list(HealthCheck), derandomize=True
)
def test_every_check_passes_on_job_specs_with_a_supervisor_section(case, server):
    """More specs than above, every one with a supervisor section (any estimator's)."""
    body = case.body if isinstance(case.body, dict) else {}
    if not isinstance(body.get("supervisor"), dict):
        return
    _check(case, server)


def _supervisor_variants() -> dict[str, dict[str, Any]]:
    section = _spec()["components"]["schemas"]["JobCreate"]["properties"]["supervisor"]
    return {v["properties"]["estimator"]["const"]: v for v in section["anyOf"]}


def test_the_supervisor_schema_says_what_its_validators_check():
    variants = _supervisor_variants()
    assert "estimator" not in variants["model"].get("required", [])  # the default's
    assert all("estimator" in v["required"] for k, v in variants.items() if k != "model")
    classifier, risk = variants["classifier"]["properties"], variants["risk"]["properties"]
    assert classifier["classifier_hidden"]["items"]["minimum"] == 1
    assert risk["risk_hidden"]["items"]["minimum"] == 1
    assert classifier["judge"]["anyOf"] == [{"const": "state"}, {"type": "null"}]
    assert variants["model"]["not"]["properties"] == {
        "lookahead": {"const": 0},
        "judge": {"const": "action"},
    }
    # Another estimator's setting, dropped at its default, is allowed at that value only.
    assert variants["value"]["properties"]["lookahead"]["const"] == 100
    assert variants["model"]["properties"]["risk_recall"]["const"] == 0.9
    assert variants["risk"]["properties"]["simulator_horizon"]["const"] == 10
    assert "takeover_margin, when a number, below release_margin" in variants["risk"]["description"]
