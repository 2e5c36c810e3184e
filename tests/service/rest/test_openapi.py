"""Schemathesis against the service's own OpenAPI spec, on a real server: whatever it is
sent, it answers without a server error, and data outside the schema is rejected."""

import pytest
import schemathesis
import torch
from hypothesis import HealthCheck, settings
from schemathesis.checks import negative_data_rejection, not_a_server_error

from service.rest import create_app
from service.settings import ServiceSettings
from tests.service.live import ThreadServer, auth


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


@schema.parametrize()
@settings(max_examples=20, deadline=None, suppress_health_check=list(HealthCheck))
def test_no_server_error_and_bad_data_rejected(case, server):
    if case.path.endswith("/events"):
        # A stream that ends only with its job; its status and content type are checked
        # on a finished job in test_api.py.
        return
    case.call_and_validate(
        base_url=server.url,
        headers=auth(),
        checks=[not_a_server_error, negative_data_rejection],
    )
