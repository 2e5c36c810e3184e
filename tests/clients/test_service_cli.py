"""The CLI against a real service: submit per seed, watch, metrics, plot, stop, workers."""

import json

import pytest

from clients.cli import main
from clients.cli.plot import _is_job_id
from tests.clients.test_cli import TINY
from tests.service.live import TOKEN, ThreadServer, wait_for


@pytest.fixture
def service(tmp_path, monkeypatch):
    monkeypatch.setenv("SHEPHERD_TOKEN", TOKEN)
    with ThreadServer(tmp_path / "data", max_jobs=2, poll_seconds=0.2) as server:
        yield server


def job_ids(out):
    return [line.split()[1] for line in out.splitlines() if line.startswith("submitted ")]


def test_submit_seeds_watch_metrics_plot(service, tmp_path, capsys):
    url = ["--url", service.url]
    submit = ["submit", "--task", "FetchReach-v4", "--seeds", "0,1", *TINY, *url]
    submit.remove("--no-progress")
    assert main([*submit, "--idempotency-key", "grid-1"]) == 0
    ids = job_ids(capsys.readouterr().out)
    assert len(ids) == 2
    # The same command again (a retry) makes no new jobs.
    assert main([*submit, "--idempotency-key", "grid-1"]) == 0
    assert job_ids(capsys.readouterr().out) == ids
    seeds = {service.client().get(f"/jobs/{i}").json()["spec"]["seed"] for i in ids}
    assert seeds == {0, 1}

    assert main(["status", "--watch", *url]) == 0
    out = capsys.readouterr().out
    assert all(f"{i}  succeeded" in out for i in ids)

    assert main(["status", ids[0], *url]) == 0
    assert "200/200 steps" in capsys.readouterr().out

    assert main(["metrics", ids[0], "--kind", "eval", *url]) == 0
    rows = [json.loads(line) for line in capsys.readouterr().out.splitlines()]
    assert [r["env_steps"] for r in rows] == [100, 200]

    png = tmp_path / "job.png"
    assert main(["plot", ids[0], "-o", str(png), *url]) == 0
    assert png.read_bytes()[:4] == b"\x89PNG"
    # A run directory is still plotted as before, here the job's own.
    assert main(["plot", str(service.settings.data_dir / "runs" / ids[0]), "-o", str(png)]) == 0
    assert "final success" in capsys.readouterr().out


def test_stop_keeps_the_checkpoint_and_workers_shows_what_runs(service, capsys):
    url = ["--url", service.url]
    argv = ["submit", "--task", "FetchReach-v4", *TINY, "--steps", "100000", *url]
    argv.remove("--no-progress")
    assert main([*argv, "--set", "schedule.checkpoint_every=100"]) == 0
    (job_id,) = job_ids(capsys.readouterr().out)
    run_dir = service.settings.data_dir / "runs" / job_id
    wait_for("a checkpoint", lambda: (run_dir / "checkpoint.pt").exists())

    assert main(["workers", *url]) == 0
    assert f"job {job_id}" in capsys.readouterr().out
    assert main(["stop", job_id, *url]) == 0
    stopping = capsys.readouterr().out
    assert job_id in stopping and ("stopping" in stopping or "stopped" in stopping)
    http = service.client()
    job = wait_for(
        "the job to stop",
        lambda: (j := http.get(f"/jobs/{job_id}").json())["status"] == "stopped" and j,
    )
    assert job["reason"] is None and (run_dir / "checkpoint.pt").exists()
    assert main(["workers", *url]) == 0
    assert "0 worker(s)" in capsys.readouterr().out
    # Resumed, it runs again from its checkpoint; stopped again, it keeps it.
    assert main(["resume", job_id, *url]) == 0
    assert job_id in capsys.readouterr().out
    wait_for("the job to run again", lambda: http.get(f"/jobs/{job_id}").json()["attempts"] == 2)
    assert main(["stop", job_id, *url]) == 0
    capsys.readouterr()
    wait_for(
        "the job to stop again", lambda: http.get(f"/jobs/{job_id}").json()["status"] == "stopped"
    )
    assert main(["resume", "j000000000000", *url]) == 2
    assert "no job" in capsys.readouterr().err.lower()


def test_service_errors_are_one_line(service, monkeypatch, capsys):
    assert main(["status", "--url", "http://127.0.0.1:9"]) == 1
    err = capsys.readouterr().err.strip()
    assert err.startswith("shepherd: error: cannot reach the service at http://127.0.0.1:9")
    monkeypatch.setenv("SHEPHERD_TOKEN", "wrong")
    assert main(["status", "--url", service.url]) == 2
    err = capsys.readouterr().err.strip()
    assert err == "shepherd: error: Authorization: the bearer token is wrong (HTTP 403)"
    assert main(["stop", "j000000000000", "--url", service.url]) == 2
    assert len(capsys.readouterr().err.strip().splitlines()) == 1


def test_plot_takes_a_job_id_only_when_it_is_no_path(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    assert _is_job_id("j0123456789ab")
    assert not _is_job_id("myrun") and not _is_job_id("runs/j0123456789ab")
    (tmp_path / "j0123456789ab").mkdir()
    assert not _is_job_id("j0123456789ab")  # an existing run directory of that name
