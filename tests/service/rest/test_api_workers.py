"""Jobs on simulator workers over Zenoh, through the REST service: local workers the
service starts, remote ones that join through its router with a job's token, and what
``GET /workers`` and a job's progress say of them. Real server, processes and Zenoh."""

import json
import os
import signal
import socket
import sqlite3
import stat
import subprocess
import sys

import pytest

from agent.config import ConfigError
from clients.cli import main
from service.settings import ServiceSettings
from service.store import JobStore
from service.transport.router import RouterError, SupervisedRouter
from tests.service.live import TOKEN, ThreadServer, child_env, free_port, tiny_spec, wait_for

PROBLEM = "application/problem+json"
TIMING = {"wall_time", "steps_per_second", "train_seconds"}


def learning_rows(rows):
    return [{k: v for k, v in r.items() if k not in TIMING} for r in rows]


def simulators(http, job_id):
    return [
        w
        for w in http.get("/workers").json()["workers"]
        if w["kind"] == "simulator" and w["job_id"] == job_id
    ]


def ended(http, job_id):
    job = http.get(f"/jobs/{job_id}").json()
    return job if job["status"] in ("succeeded", "failed", "stopped") else None


def test_a_job_on_a_local_worker_trains_as_the_job_in_its_own_process(tmp_path):
    spec = tiny_spec(steps=400, **{"schedule.test_set_size": 5})
    with ThreadServer(tmp_path / "data", max_jobs=2, poll_seconds=0.2) as server:
        http = server.client()
        on_worker = http.post("/jobs", json={**spec, "workers": 1}).json()
        in_process = http.post("/jobs", json={**spec, "workers": 0}).json()
        assert (on_worker["workers"], in_process["workers"]) == (1, 0)

        # While it runs, its worker is live in GET /workers and in its progress.
        (live,) = wait_for(
            "the job's worker to be live",
            lambda: [w for w in simulators(http, on_worker["id"]) if w["live"]],
            every_s=0.05,
        )
        assert live["worker_id"].startswith("local0-") and live["pid"] > 0
        assert http.get(f"/jobs/{on_worker['id']}").json()["progress"]["live_workers"] == 1

        done = wait_for("the job on a worker", lambda: ended(http, on_worker["id"]))
        same = wait_for("the job in its own process", lambda: ended(http, in_process["id"]))
        assert done["status"] == same["status"] == "succeeded", (done["reason"], same["reason"])
        rows = http.get(f"/jobs/{on_worker['id']}/metrics").json()["rows"]
        assert [r["env_steps"] for r in rows if r["kind"] == "train"] == [100, 200, 300, 400]
        assert [r["env_steps"] for r in rows if r["kind"] == "eval"] == [100, 200, 300, 400]
        # Where the episodes ran does not change them, nor what was learnt from them.
        reference = http.get(f"/jobs/{in_process['id']}/metrics").json()["rows"]
        assert learning_rows(rows) == learning_rows(reference)

        # Ended, the job lists no workers; its process wrote what its worker did.
        assert simulators(http, on_worker["id"]) == []
        assert done["progress"]["live_workers"] == 0
        status = json.loads(
            (
                server.settings.data_dir / "runs" / on_worker["id"] / "workers" / "status.json"
            ).read_text()
        )
        (worker,) = status["workers"]
        # 8 training episodes of 50 steps and 4 evaluations of the 5 test pairs
        assert (worker["live"], worker["episodes"]) == (False, 8 + 4 * 5)


def test_a_remote_worker_joins_a_job_through_the_services_router(tmp_path, monkeypatch, capsys):
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    monkeypatch.setenv("SHEPHERD_TOKEN", TOKEN)
    with ThreadServer(
        tmp_path / "data", max_jobs=1, poll_seconds=0.2, worker_listen=(endpoint,)
    ) as server:
        http = server.client()
        job = http.post("/jobs", json={**tiny_spec(steps=100_000), "workers": 1}).json()
        wait_for(
            "the job's token",
            lambda: http.get(f"/jobs/{job['id']}/worker-token").status_code == 200,
        )
        token_file = tmp_path / "remote" / "job.token"
        url = ["--url", server.url]
        assert main(["worker-token", job["id"], "-o", str(token_file), *url]) == 0
        assert f"--connect {endpoint}" in capsys.readouterr().out
        assert stat.S_IMODE(token_file.stat().st_mode) == 0o600
        remote = subprocess.Popen(
            [
                sys.executable,
                "-m",
                "clients.cli",
                "worker",
                "--connect",
                endpoint,
                "--token-file",
                str(token_file),
                "--worker-id",
                "remote1",
            ],
            env=child_env(),
            stdout=subprocess.DEVNULL,
            stderr=subprocess.DEVNULL,
        )
        try:

            def remote_worked(at_least):
                by_id = {w["worker_id"]: w for w in simulators(http, job["id"])}
                w = by_id.get("remote1")
                return w is not None and w["live"] and w["episodes"] >= at_least and w

            joined = wait_for("the remote worker's episodes", lambda: remote_worked(2))
            assert joined["pid"] is None  # on "another machine": no pid of this one
            progress = http.get(f"/jobs/{job['id']}").json()["progress"]
            assert progress["live_workers"] == 2
            assert main(["workers", *url]) == 0
            out = capsys.readouterr().out
            assert "simulator remote1" in out and "2 live simulator(s)" in out

            # The router dies: the service starts it again, and the worker goes on.
            router = server.server.config.app.state.runner.router
            os.kill(router.pid, signal.SIGKILL)
            wait_for("the router's restart", lambda: router.restarts == 1)
            # Its token went with the router, through no fault of its own: it gets work again
            # (status.json may lag the kill by half a second: the margin of 3).
            # Read once: the worker may show as not live for a moment while the router restarts.
            listed = {w["worker_id"]: w for w in simulators(http, job["id"])}.get("remote1")
            before = max(joined["episodes"], listed["episodes"] if listed else 0)
            wait_for("the remote worker after the restart", lambda: remote_worked(before + 3))

            assert http.post(f"/jobs/{job['id']}/stop").status_code == 200
            stopped = wait_for("the job to stop", lambda: ended(http, job["id"]))
            assert stopped["status"] == "stopped"
            late = http.get(f"/jobs/{job['id']}/worker-token")
            assert late.status_code == 409 and "has stopped" in late.json()["detail"]
            # The job's end reaches the remote worker through the router: it exits by itself.
            assert remote.wait(timeout=60) == 0
        finally:
            if remote.poll() is None:
                remote.kill()
                remote.wait(timeout=10)


@pytest.fixture(scope="module")
def idle(tmp_path_factory):
    """A service that takes remote workers and starts no job (max_jobs 0)."""
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    with ThreadServer(
        tmp_path_factory.mktemp("idle"), max_jobs=0, worker_listen=(endpoint,)
    ) as server:
        yield server


@pytest.mark.parametrize(
    ("workers", "detail"),
    [
        (-1, "workers: Input should be greater than or equal to 0"),
        (65, "workers: Input should be less than or equal to 64"),
        ("2", "workers: Input should be a valid integer"),
        (True, "workers: Input should be a valid integer"),
        (1.5, "workers: Input should be a valid integer"),
    ],
)
def test_bad_workers_are_refused_naming_the_field_and_store_nothing(idle, workers, detail):
    http = idle.client()
    before = http.get("/jobs").json()["total"]
    answer = http.post("/jobs", json={**tiny_spec(), "workers": workers})
    assert answer.status_code == 422 and answer.headers["content-type"] == PROBLEM
    assert detail in answer.json()["detail"]
    assert http.get("/jobs").json()["total"] == before


def test_the_worker_token_needs_the_write_token_and_a_job_with_workers(idle):
    http = idle.client()
    queued = http.post("/jobs", json={**tiny_spec(), "workers": 1}).json()
    path = f"/jobs/{queued['id']}/worker-token"
    no_token = idle.client(token=None).get(path)
    assert no_token.status_code == 401 and no_token.headers["content-type"] == PROBLEM
    assert idle.client(token="not-" + TOKEN).get(path).status_code == 403
    not_yet = http.get(path)
    assert not_yet.status_code == 409 and "has no worker token yet" in not_yet.json()["detail"]
    in_process = http.post("/jobs", json={**tiny_spec(), "workers": 0}).json()
    refused = http.get(f"/jobs/{in_process['id']}/worker-token")
    assert refused.status_code == 409 and "workers 0" in refused.json()["detail"]
    # A spec that names none gets the service's default: none, it collects in its process.
    assert http.post("/jobs", json=tiny_spec(seed=2)).json()["workers"] == 0
    assert http.get("/jobs/j000000000000/worker-token").status_code == 404
    # Same key, other workers: another request, not the job made before.
    first = http.post("/jobs", json=tiny_spec(seed=3), headers={"Idempotency-Key": "w"})
    other = http.post(
        "/jobs", json={**tiny_spec(seed=3), "workers": 2}, headers={"Idempotency-Key": "w"}
    )
    assert first.status_code == 201 and other.status_code == 409


def test_submit_asks_for_workers_and_the_service_refuses_bad_ones(idle, monkeypatch, capsys):
    monkeypatch.setenv("SHEPHERD_TOKEN", TOKEN)
    argv = ["submit", "--task", "FetchReach-v4", "--steps", "200", "--url", idle.url]
    assert main([*argv, "--workers", "2"]) == 0
    job_id = capsys.readouterr().out.split()[1]
    assert idle.client().get(f"/jobs/{job_id}").json()["workers"] == 2
    assert main([*argv, "--workers", "-1"]) == 2
    assert "workers: Input should be greater than or equal to 0" in capsys.readouterr().err


def test_the_token_stays_private_with_open_reads_and_no_router_no_token(tmp_path):
    with ThreadServer(tmp_path / "data", max_jobs=0, open_reads=True) as server:
        job = server.client().post("/jobs", json={**tiny_spec(), "workers": 1}).json()
        anyone = server.client(token=None)
        assert anyone.get(f"/jobs/{job['id']}").json()["workers"] == 1
        assert anyone.get(f"/jobs/{job['id']}/worker-token").status_code == 401
        answer = server.client().get(f"/jobs/{job['id']}/worker-token")
        assert answer.status_code == 409 and "--worker-listen" in answer.json()["detail"]
        listing = anyone.get("/workers").json()
        assert listing["worker_listen"] == [] and "no remote workers" in listing["note"]


def test_bad_worker_settings_name_the_field(tmp_path):
    with pytest.raises(ConfigError, match="workers: Input should be greater than or equal"):
        ServiceSettings.build(data_dir=tmp_path, token="t", workers=-1)
    with pytest.raises(ConfigError, match="worker_listen: .*not of the form tcp/HOST:PORT"):
        ServiceSettings.build(data_dir=tmp_path, token="t", worker_listen=("0.0.0.0:7447",))


def test_a_router_whose_port_is_taken_fails_the_start_naming_the_setting(tmp_path):
    with socket.socket() as taken:
        taken.bind(("127.0.0.1", 0))
        taken.listen()
        endpoint = f"tcp/127.0.0.1:{taken.getsockname()[1]}"
        router = SupervisedRouter((endpoint,), tmp_path / "router.log")
        with pytest.raises(RouterError, match=f"worker_listen: .* on {endpoint} did not start"):
            router.start()
    assert router.pid is None


def test_a_store_from_before_workers_keeps_its_jobs(tmp_path):
    path = tmp_path / "jobs.sqlite"
    old = sqlite3.connect(path)
    old.executescript(
        "CREATE TABLE jobs (seq INTEGER PRIMARY KEY AUTOINCREMENT, id TEXT NOT NULL UNIQUE,"
        " spec TEXT NOT NULL, spec_hash TEXT NOT NULL, idempotency_key TEXT UNIQUE,"
        " status TEXT NOT NULL, reason TEXT, pid INTEGER, attempts INTEGER NOT NULL DEFAULT 0,"
        " created_at REAL NOT NULL, started_at REAL, finished_at REAL);"
        "INSERT INTO jobs (id, spec, spec_hash, status, created_at)"
        " VALUES ('j0123456789ab', '{\"steps\": 5}', 'h', 'succeeded', 1.0);"
    )
    old.commit()
    old.close()
    store = JobStore(path)
    job = store.get("j0123456789ab")
    store.close()
    assert job is not None and (job.spec, job.status, job.workers) == ({"steps": 5}, "succeeded", 0)
