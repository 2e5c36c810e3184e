"""``shepherd serve --ray``: jobs placed by a real two-node Ray cluster on loopback, in a
network namespace of the test's own; stop and resume of a job on a node."""

import json
import sys

import pytest

from tests.service.live import child_env
from tests.service.placement.loopback_cluster import loopback_cluster, why_not

pytestmark = pytest.mark.skipif(why_not() is not None, reason=str(why_not()))


def test_jobs_land_on_both_nodes_and_stop_and_resume_there(tmp_path, monkeypatch):
    for name, value in child_env().items():
        monkeypatch.setenv(name, value)
    monkeypatch.setenv("SHEPHERD_CACHE", str(tmp_path / "cache"))
    data = tmp_path / "data"
    data.mkdir()
    with loopback_cluster(cpus=(1, 1)) as cluster:
        nodes = cluster.nodes()
        assert {n["ip"] for n in nodes} == {"127.0.0.1"} and len(nodes) == 2
        driver = [sys.executable, "-m", "tests.service.placement.cluster_service_driver"]
        done = cluster.run([*driver, str(data), cluster.address], timeout=900)
    assert done.returncode == 0, done.stdout[-4000:] + done.stderr[-4000:]
    facts = json.loads(done.stdout.strip().splitlines()[-1])
    ids = {n["id"][:8] for n in nodes}
    jobs = facts["jobs"]
    assert [j["status"] for j in jobs] == ["succeeded"] * 4, jobs
    on = {j["node"].split("(")[1].rstrip(")") for j in jobs}
    assert on == ids  # the cluster used both nodes
    assert all(j["node"].startswith("127.0.0.1 ") for j in jobs)
    process = [w for w in facts["workers"] if w["kind"] == "job-process"]
    assert process and all(w["node"] is not None for w in process)
    long = jobs[-1]
    assert long["attempts"] == 2  # stopped on its node, resumed
    assert 0 < facts["stopped_at"] < 2000
    for job in jobs:
        rows = [tuple(r) for r in facts["rows"][job["id"]]]
        assert len(rows) == len(set(rows)), job  # every row once, across the resume
        assert ("eval", 200 if job is not long else 2000) in rows
    assert facts["health"]["jobs"]["succeeded"] == 4
