"""A job's REST progress names the phase its process is in, with its count, while it runs:
the supervisor's RoA calibration, Q^G's guide rollouts, fit and measurement, and then
training (a real uvicorn server, a real job process)."""

from __future__ import annotations

import time

import pytest

from agent.progress import FITTING_QG, GUIDE_ROLLOUTS, MEASURING_QG, ROA_CALIBRATION, TRAINING
from tests.service.live import ThreadServer, tiny_spec

QG_STEPS = 200


def test_a_qfilter_job_shows_each_phase_while_it_runs(tmp_path, monkeypatch) -> None:
    # A cache of its own: every fit runs in the job's process rather than being loaded.
    monkeypatch.setenv("SHEPHERD_CACHE", str(tmp_path / "cache"))
    settings = {
        "guidance.qg_collect_steps": 1000,
        "guidance.qg_gradient_steps": QG_STEPS,
        "supervisor.enabled": True,
        "supervisor.starts": 4,
        "supervisor.check_samples": 30,
        "supervisor.conservatism_samples": 30,
        "schedule.test_set_size": 10,
        "td3.hidden": [16],
        "td3.batch_size": 16,
    }
    spec = {**tiny_spec(task="CartPoleGoal-v0", method="qfilter", **settings), "workers": 0}
    seen: list[tuple[str, int, int | None]] = []
    with ThreadServer(tmp_path / "data") as server, server.client() as http:
        job_id = http.post("/jobs", json=spec).json()["id"]
        deadline = time.monotonic() + 600
        while time.monotonic() < deadline:
            job = http.get(f"/jobs/{job_id}").json()
            p = job["progress"]
            if p["phase"] is not None and (
                not seen or seen[-1][:2] != (p["phase"], p["phase_done"])
            ):
                seen.append((p["phase"], p["phase_done"], p["phase_total"]))
            if job["status"] in ("succeeded", "failed"):
                break
            time.sleep(0.05)
        else:
            pytest.fail(f"the job did not end; phases seen: {seen}")
    assert job["status"] == "succeeded", job["reason"]
    phases = list(dict.fromkeys(phase for phase, _, _ in seen))
    expected = [ROA_CALIBRATION, GUIDE_ROLLOUTS, FITTING_QG, MEASURING_QG, TRAINING]
    assert [p for p in phases if p in expected] == expected, seen
    fitting = [(done, total) for phase, done, total in seen if phase == FITTING_QG]
    # The fit seen part-way, and its counts are its gradient steps.
    assert any(0 < done < QG_STEPS for done, _ in fitting), fitting
    assert all(total == QG_STEPS for _, total in fitting)
    assert seen[-1] == (TRAINING, 200, 200)
    final = job["progress"]
    assert final["env_steps"] == 200 and final["phase_rate"] is not None
