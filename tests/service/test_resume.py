"""A stopped job resumed through the API: queued again, it continues from its last
checkpoint with every metric row exactly once."""

from agent.run_dir import RunDirectory
from tests.service.live import ThreadServer, tiny_spec, wait_for


def status_of(http, job_id):
    return http.get(f"/jobs/{job_id}").json()


def test_a_stopped_job_resumes_from_its_checkpoint_with_continuous_metrics(tmp_path):
    spec = tiny_spec(steps=1200, **{"schedule.checkpoint_every": 200, "schedule.eval_every": 400})
    with ThreadServer(tmp_path / "data", max_jobs=1, poll_seconds=0.2, workers=0) as server:
        http = server.client()
        job = http.post("/jobs", json=spec).json()
        run = RunDirectory(server.settings.data_dir / "runs" / job["id"])
        wait_for(
            "a checkpoint before the end",
            lambda: (
                run.checkpoint_path.exists() and status_of(http, job["id"])["status"] == "running"
            ),
            every_s=0.05,
        )
        assert http.post(f"/jobs/{job['id']}/stop").status_code == 200
        stopped = wait_for(
            "the job to stop",
            lambda: (j := status_of(http, job["id"]))["status"] != "stopping" and j,
        )
        assert stopped["status"] == "stopped", stopped["reason"]
        at_stop = run.load_checkpoint()["counters"]["env_steps"]
        before = run.read_metrics()
        assert 0 < at_stop < 1200

        # Only a stopped or failed job resumes; nothing else about the job changes.
        assert http.post("/jobs/j000000000000/resume").status_code == 404
        assert server.client(token=None).post(f"/jobs/{job['id']}/resume").status_code == 401
        resumed = http.post(f"/jobs/{job['id']}/resume")
        assert resumed.status_code == 200
        assert resumed.json()["status"] in ("queued", "running")
        assert resumed.json()["reason"] is None and resumed.json()["finished_at"] is None
        again = http.post(f"/jobs/{job['id']}/resume")
        if again.status_code != 200:  # it may have ended already on a fast machine
            assert again.status_code == 409 and "only a stopped or failed job" in again.text

        done = wait_for(
            "the resumed job to end",
            lambda: (j := status_of(http, job["id"]))["status"] in ("succeeded", "failed") and j,
        )
        assert done["status"] == "succeeded", done["reason"]
        assert done["attempts"] == 2
        finished = http.post(f"/jobs/{job['id']}/resume")
        assert finished.status_code == 409 and "is succeeded" in finished.json()["detail"]

    after = run.read_metrics()
    assert [r["env_steps"] for r in after if r["kind"] == "train"] == list(range(100, 1201, 100))
    assert [r["env_steps"] for r in after if r["kind"] == "eval"] == [400, 800, 1200]
    kept = [r for r in before if r["env_steps"] <= at_stop]
    assert after[: len(kept)] == kept
