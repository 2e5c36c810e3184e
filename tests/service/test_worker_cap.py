"""The service's cap on local simulator workers of all running jobs together: a queued
job whose workers do not fit waits, in order, until a running job's workers end. Real
server, job processes and worker processes."""

import pytest

from service.settings import ServiceSettings
from tests.service.live import ThreadServer, tiny_spec, wait_for


def status_of(http, job_id):
    return http.get(f"/jobs/{job_id}").json()["status"]


def test_a_job_whose_workers_do_not_fit_waits_for_the_running_one(tmp_path):
    spec = tiny_spec(steps=600)
    with ThreadServer(
        tmp_path / "data",
        max_jobs=2,
        max_workers_per_job=2,
        max_workers_total=2,
        poll_seconds=0.2,
        workers=0,
    ) as server:
        http = server.client()
        first = http.post("/jobs", json={**spec, "workers": 2}).json()
        wait_for("the first job to run", lambda: status_of(http, first["id"]) == "running")
        second = http.post("/jobs", json={**spec, "workers": 1}).json()
        # max_jobs would let it start; the workers' total does not: it starts once the
        # first has ended.
        for job in (first, second):
            wait_for(
                "the jobs to end",
                lambda j=job: status_of(http, j["id"]) in ("succeeded", "failed"),
                300,
            )
        a, b = (http.get(f"/jobs/{j['id']}").json() for j in (first, second))
        assert a["status"] == b["status"] == "succeeded"
        assert b["started_at"] >= a["finished_at"]


def test_the_total_may_not_be_below_the_per_job_cap(tmp_path):
    with pytest.raises(ValueError, match="max_workers_total: 1 is below max_workers_per_job"):
        ServiceSettings.build(
            data_dir=tmp_path, token="t" * 32, max_workers_per_job=2, max_workers_total=1
        )
