"""The dashboard shows the phase a job is in before training (here Q^G's fit) with its
count, in the jobs table and on the job's page: a real ``shepherd serve`` and job, in
Debian's headless Chromium."""

from __future__ import annotations

import re
from pathlib import Path

import pytest

from agent.progress import FITTING_QG
from tests.service.live import ServiceProcess, tiny_spec
from tests.service.rest.test_dashboard_browser import ARGS, CHROMIUM, printed_login_url

pytestmark = pytest.mark.skipif(
    not Path(CHROMIUM).exists(), reason="needs Chromium (.ci/run installs Debian's)"
)
QG_STEPS = 5000
"""Long enough to watch: the job is stopped once the pages have shown it."""


def test_the_pages_show_the_phase_before_training(tmp_path, monkeypatch) -> None:
    from playwright.sync_api import sync_playwright

    monkeypatch.setenv("SHEPHERD_CACHE", str(tmp_path / "cache"))
    data = tmp_path / "data"
    data.mkdir()
    proc = ServiceProcess(data, "--max-jobs", "1").start()
    settings = {
        "guidance.qg_collect_steps": 300,
        "guidance.qg_gradient_steps": QG_STEPS,
        "td3.hidden": [16],
        "schedule.test_set_size": 2,
    }
    spec = {**tiny_spec(task="CartPoleGoal-v0", method="qfilter", **settings), "workers": 0}
    try:
        with proc.client() as http:
            job_id = http.post("/jobs", json=spec).json()["id"]
        with sync_playwright() as p:
            browser = p.chromium.launch(executable_path=CHROMIUM, args=ARGS)
            page = browser.new_page()
            errors: list[str] = []
            page.on("console", lambda m: errors.append(m.text) if m.type == "error" else None)
            page.on("pageerror", lambda e: errors.append(str(e)))
            page.goto(printed_login_url(proc))
            phase = page.locator(f'tr[data-job="{job_id}"] td.env-steps .phase')
            phase.filter(has_text=FITTING_QG).wait_for(timeout=240_000)
            shown = phase.inner_text()
            assert re.search(rf"{re.escape(FITTING_QG)} \d+ / {QG_STEPS}", shown), shown
            page.goto(f"{proc.url}/job/{job_id}")
            line = page.locator("#progress")
            line.filter(has_text=FITTING_QG).wait_for(timeout=60_000)
            assert re.search(rf"{re.escape(FITTING_QG)} \d+ / {QG_STEPS}", line.inner_text())
            browser.close()
        assert errors == []
        with proc.client() as http:
            assert http.post(f"/jobs/{job_id}/stop").status_code == 200
    finally:
        proc.stop()
