"""``schemathesis run`` with every check against a real ``shepherd serve``, as a user
would try the API: each phase (coverage, fuzzing, stateful) for a bounded number of cases.
No failure: no server error, and the OpenAPI schema says what the server enforces (a
request it allows is accepted, one it forbids refused, headers as documented), but for
what a job spec's schema cannot say (``spec_gaps.py``)."""

import subprocess
import sys
from pathlib import Path

import pytest

from tests.service.live import TOKEN, ServiceProcess, child_env

SCHEMATHESIS = Path(sys.executable).with_name("schemathesis")


@pytest.fixture(scope="module")
def service(tmp_path_factory):
    # max_jobs 0: the specs it accepts are stored as jobs and never trained.
    live = ServiceProcess(tmp_path_factory.mktemp("st") / "data", "--max-jobs", "0").start()
    yield live
    live.stop()


@pytest.mark.slow  # minutes: the coverage phase alone sends about 800 requests
@pytest.mark.skipif(not SCHEMATHESIS.exists(), reason="schemathesis (the dev extra) is missing")
def test_schemathesis_with_all_checks_finds_no_failure(service, tmp_path):
    command = [
        str(SCHEMATHESIS),
        "run",
        f"{service.url}/openapi.json",
        "-H",
        f"Authorization: Bearer {TOKEN}",
        "--checks",
        "all",
        "--max-examples",
        "8",
        "--seed",
        "1",
        # One worker: hypothesis' lambda descriptions are not thread-safe (a runtime error
        # of schemathesis itself, not a finding).
        "--workers",
        "1",
        "--request-timeout",
        "30",
        "--report-dir",
        str(tmp_path),
    ]
    # The tasks and guides it cannot list, and the margins' order (spec_gaps.py), as the
    # in-process run leaves them out.
    env = {**child_env(), "SCHEMATHESIS_HOOKS": "tests.service.rest.schemathesis_hooks"}
    done = subprocess.run(
        command, capture_output=True, text=True, timeout=600, env=env, cwd=tmp_path
    )
    assert done.returncode == 0, done.stdout[-6000:] + done.stderr[-2000:]
    assert "No issues found" in done.stdout or " passed" in done.stdout
