"""``shepherd serve --ray``: jobs placed by a real two-node Ray cluster on loopback, in a
network namespace of the test's own; stop and resume of a job on a node."""

import json
import sys

import pytest

from tests.service.live import child_env
from tests.service.placement.loopback_cluster import loopback_cluster, why_not

pytestmark = pytest.mark.skipif(why_not() is not None, reason=str(why_not()))

DRIVER = [sys.executable, "-m", "tests.service.placement.cluster_service_driver"]


def private(tmp_path, monkeypatch):
    """Job processes import this checkout, and keep their caches to the test."""
    for name, value in child_env().items():
        monkeypatch.setenv(name, value)
    monkeypatch.setenv("SHEPHERD_CACHE", str(tmp_path / "cache"))
    data = tmp_path / "data"
    data.mkdir()
    return data


def test_jobs_land_on_both_nodes_and_stop_and_resume_there(tmp_path, monkeypatch):
    data = private(tmp_path, monkeypatch)
    with loopback_cluster(cpus=(1, 1)) as cluster:
        nodes = cluster.nodes()
        assert {n["ip"] for n in nodes} == {"127.0.0.1"} and len(nodes) == 2
        done = cluster.run([*DRIVER, "spread", str(data), cluster.address], timeout=900)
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


@pytest.mark.slow  # a minute and a half each; run with -m slow
def test_a_job_whose_node_is_lost_resumes_on_another(tmp_path, monkeypatch):
    """The node's raylet SIGKILLed mid-job: the service queues the job again, Ray places it
    on a node that joins later, and it resumes from its checkpoint, each row once."""
    data = private(tmp_path, monkeypatch)
    with loopback_cluster(cpus=(0,)) as cluster:  # the head has no CPUs to run it on
        cluster.add_node(1)
        done = cluster.run([*DRIVER, "node-loss", str(data), cluster.address], timeout=900)
    assert done.returncode == 0, done.stdout[-4000:] + done.stderr[-4000:]
    facts = json.loads(done.stdout.strip().splitlines()[-1])
    job = facts["job"]
    assert job["status"] == "succeeded", job
    # Two at least: Ray may place the next attempt on the lost node before it has noticed
    # the loss, and that attempt is lost too.
    assert job["attempts"] >= 2 and job["reason"] is None
    assert job["node"] != facts["first_node"]  # resumed on the node that joined
    rows = [tuple(r) for r in facts["rows"]]
    assert len(rows) == len(set(rows)) and ("eval", 1500) in rows


@pytest.mark.slow  # a minute and a half each; run with -m slow
def test_a_service_killed_mid_job_resumes_it_once_after_a_restart(tmp_path, monkeypatch):
    """``shepherd serve --ray`` SIGKILLed: the job's actor dies with the service that owned
    it, the restarted service waits for the run to be let go, and the job resumes from its
    checkpoint: one trainer at a time, each row once."""
    data = private(tmp_path, monkeypatch)
    with loopback_cluster(cpus=(1, 1)) as cluster:
        done = cluster.run([*DRIVER, "restart", str(data), cluster.address], timeout=900)
    assert done.returncode == 0, done.stdout[-4000:] + done.stderr[-4000:]
    facts = json.loads(done.stdout.strip().splitlines()[-1])
    job = facts["job"]
    assert job["status"] == "succeeded" and job["reason"] is None, job
    assert job["attempts"] == 2
    rows = [tuple(r) for r in facts["rows"]]
    assert len(rows) == len(set(rows)) and ("eval", 1500) in rows
    assert 0 < facts["before"] < 1500


@pytest.mark.slow  # two minutes and a half; run with -m slow
def test_the_head_going_away_is_reported_and_the_service_stays(tmp_path, monkeypatch):
    """The head's GCS SIGKILLed mid-job: /healthz and the job's reason say so within
    seconds, and the service still answers after the 60 s past which Ray's driver would
    have ended its process."""
    data = private(tmp_path, monkeypatch)
    with loopback_cluster(cpus=(1,)) as cluster:
        done = cluster.run([*DRIVER, "head-lost", str(data), cluster.address], timeout=900)
    assert done.returncode == 0, done.stdout[-4000:] + done.stderr[-4000:]
    facts = json.loads(done.stdout.strip().splitlines()[-1])
    assert facts["before"]["status"] == "ok" and facts["before"]["cluster"] == "127.0.0.1:6390"
    after = facts["after"]
    assert after["status"] == "cluster-lost"
    assert after["cluster_lost"].startswith("the Ray head at 127.0.0.1:6390 stopped answering")
    assert facts["job_reason"] == after["cluster_lost"]
    assert facts["still"] == "cluster-lost"
