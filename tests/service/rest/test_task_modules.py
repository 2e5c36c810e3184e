"""The service imports task modules only from its allow-list (``task_modules``), as it
does guides: a job naming a task by import path from any other module is refused with a
422 that names the setting; once allowed, the job's process imports it and trains."""

from __future__ import annotations

from tests.controllers.reach_target import MODULE
from tests.service.live import ThreadServer, tiny_spec, wait_for

TASK = f"{MODULE}:ReachTarget-v0"


def _spec(task: str) -> dict:
    return {**tiny_spec(task=task, method="linear", **{"td3.hidden": [16]}), "workers": 0}


def test_a_task_module_off_the_allow_list_is_refused_naming_the_setting(tmp_path) -> None:
    with ThreadServer(tmp_path / "data", max_jobs=0) as server, server.client() as http:
        answer = http.post("/jobs", json=_spec(TASK))
        assert answer.status_code == 422
        detail = answer.json()["detail"]
        assert detail.startswith("task: ") and "task_modules" in detail
        assert "--task-module" in detail and "allowed: none" in detail
        assert http.get("/jobs").json()["total"] == 0


def test_an_allowed_task_module_trains_and_its_lacks_are_refused(tmp_path) -> None:
    with (
        ThreadServer(tmp_path / "data", task_modules=("tests.controllers",)) as server,
        server.client() as http,
    ):
        lacking = http.post("/jobs", json=_spec(f"{MODULE}:NoSuccess-v0"))
        assert lacking.status_code == 422 and "info['is_success']" in lacking.json()["detail"]
        created = http.post("/jobs", json=_spec(TASK))
        assert created.status_code == 201, created.text
        job_id = created.json()["id"]

        def ended() -> dict | None:
            job = http.get(f"/jobs/{job_id}").json()
            return job if job["status"] in ("succeeded", "failed") else None

        job = wait_for("the job to end", ended, timeout_s=300)
        assert job["status"] == "succeeded", job["reason"]
        assert job["spec"]["task"] == TASK and job["progress"]["env_steps"] == 200
