"""The dashboard in a real headless Chromium (Debian's, driven by playwright) against a
real ``shepherd serve`` training a real job: the table's env steps rise without a reload,
the job page draws its curves, stop works, no token shows no data, and the console stays
free of errors. Each page's screenshot is taken here, into the test's temporary folder, or
into ``$SHEPHERD_SCREENSHOTS`` when set (``SHEPHERD_SCREENSHOTS=docs/figures`` renews the
README's): a test run leaves the working tree as it was."""

from __future__ import annotations

import os
import re
import shutil
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import httpx
import pytest

from tests.service.live import REPO, TOKEN, ServiceProcess, tiny_spec

CHROMIUM = shutil.which("chromium") or "/usr/bin/chromium"
ARGS = [
    "--no-sandbox",
    "--disable-gpu",
    "--disable-background-networking",
    "--disable-component-update",
    "--disable-sync",
    "--no-first-run",
]


@pytest.fixture(scope="module")
def figures(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """Where the screenshots go."""
    chosen = os.environ.get("SHEPHERD_SCREENSHOTS")
    return (REPO / chosen) if chosen else tmp_path_factory.mktemp("screenshots")


pytestmark = pytest.mark.skipif(
    not Path(CHROMIUM).exists(), reason="needs Chromium (.ci/run installs Debian's)"
)


@pytest.fixture(scope="module")
def service(tmp_path_factory: pytest.TempPathFactory) -> Iterator[tuple[ServiceProcess, str]]:
    """One ``shepherd serve`` and one job long enough to watch: FetchReach with the linear
    filter (BC loss and filter fraction logged), evaluated every 400 env steps."""
    data = tmp_path_factory.mktemp("dashboard") / "data"
    data.mkdir()
    proc = ServiceProcess(data, "--max-jobs", "1").start()
    spec = tiny_spec(
        steps=100_000,
        method="linear",
        **{"schedule.eval_every": 400, "schedule.checkpoint_every": 400},
    )
    with proc.client() as client:
        job = client.post("/jobs", json={**spec, "workers": 0}).json()
    try:
        yield proc, job["id"]
    finally:
        proc.stop()


def printed_login_url(proc: ServiceProcess) -> str:
    """The dashboard's address as ``shepherd serve`` printed it."""
    printed = (proc.data_dir.parent / "serve.log").read_text()
    found = re.search(r"^dashboard: (\S+)$", printed, re.MULTILINE)
    assert found, printed
    assert found[1] == f"{proc.url}/?token={TOKEN}"
    return found[1]


@pytest.fixture(scope="module")
def browser() -> Iterator[Any]:
    from playwright.sync_api import sync_playwright

    with sync_playwright() as p:
        chromium = p.chromium.launch(executable_path=CHROMIUM, args=ARGS)
        yield chromium
        chromium.close()


@pytest.fixture(scope="module")
def logged_in(browser: Any, service: tuple[ServiceProcess, str]) -> Iterator[tuple[Any, list[str]]]:
    """A browser context that opened the login URL; the console's errors it collects."""
    context = browser.new_context(viewport={"width": 1500, "height": 900})
    page = context.new_page()
    errors: list[str] = []
    page.on("console", lambda m: errors.append(m.text) if m.type == "error" else None)
    page.on("pageerror", lambda e: errors.append(str(e)))
    page.goto(printed_login_url(service[0]))
    yield page, errors
    context.close()


def test_login_url_drops_the_token_and_keeps_an_httponly_session(logged_in: Any) -> None:
    page, errors = logged_in
    assert "token" not in page.url
    cookies = page.context.cookies()
    assert [(c["name"], c["httpOnly"], c["sameSite"]) for c in cookies] == [
        ("shepherd_session", True, "Strict")
    ]
    assert page.evaluate("document.cookie") == ""  # no script reads it
    assert errors == []


def test_table_shows_the_job_and_its_steps_rise_without_reload(
    logged_in: Any, service: tuple[ServiceProcess, str], figures: Path
) -> None:
    page, errors = logged_in
    job_id = service[1]
    page.evaluate("window.notReloaded = true")
    cell = page.locator(f'tr[data-job="{job_id}"] td.env-steps')
    cell.wait_for(timeout=30_000)
    # The table follows the event stream: while the steps rise, the page reads no GET
    # /jobs (polling every 2 s would make one per rise at least) and opens one stream.
    reads: list[str] = []
    page.on(
        "request", lambda r: reads.append(r.url) if "/jobs" in r.url or "events" in r.url else None
    )
    seen = []
    watched = time.monotonic()
    for _ in range(3):
        page.wait_for_function(
            "([id, after]) => { const c = document.querySelector("
            '`tr[data-job="${id}"] td.env-steps`); return c && Number(c.dataset.steps) > after; }',
            arg=[job_id, seen[-1] if seen else 0],
            timeout=90_000,
        )
        seen.append(int(cell.get_attribute("data-steps")))
    assert seen == sorted(seen) and seen[0] < seen[-1]
    assert page.evaluate("window.notReloaded") is True
    # At least 6 s watched: a 2 s poll would have read GET /jobs three times.
    page.wait_for_timeout(max(0.0, 6.0 - (time.monotonic() - watched)) * 1000)
    assert reads == [], reads  # the stream opened with the page, and stays open
    assert page.evaluate("document.getElementById('error').textContent") == ""
    row = page.locator(f'tr[data-job="{job_id}"]').inner_text()
    assert "FetchReach-v4" in row and "linear" in row and "/ 100000" in row
    figures.mkdir(parents=True, exist_ok=True)
    page.screenshot(path=str(figures / "dashboard-jobs.png"))
    assert errors == []


def test_job_page_draws_its_curves_and_stop_works(
    logged_in: Any, service: tuple[ServiceProcess, str], figures: Path
) -> None:
    page, errors = logged_in
    job_id = service[1]
    page.click(f'a[href="/job/{job_id}"]')
    page.wait_for_url(f"**/job/{job_id}")
    charts = ("chart-success", "chart-bc", "chart-filter", "chart-takeover", "chart-violations")
    for chart in charts:
        page.wait_for_function(
            f"() => Number(document.getElementById('{chart}').dataset.points) >= 2", timeout=120_000
        )
        assert page.locator(f"#{chart} polyline.series").count() == 1
    assert '"method": "linear"' in page.inner_text("#config")
    # Linear imitates the task's built-in guide; unsupervised, nothing takes over.
    guides = page.inner_text("#guides")
    assert guides == "guide imitated: built-in · takes over: none (unsupervised)", guides
    page.wait_for_function(
        "() => document.getElementById('log').textContent.length > 0", timeout=30_000
    )
    page.locator('#workers tr[data-kind="job-process"]').wait_for(timeout=30_000)
    page.screenshot(path=str(figures / "dashboard-job.png"), full_page=True)
    page.click("#stop")
    page.wait_for_function(
        "() => document.getElementById('status').textContent === 'stopped'", timeout=90_000
    )
    assert page.is_enabled("#resume") and not page.is_enabled("#stop")
    with service[0].client() as client:
        stopped = client.get(f"/jobs/{job_id}").json()
    assert stopped["status"] == "stopped"
    page.click("#resume")
    page.wait_for_function(
        "() => document.getElementById('status').textContent === 'running'", timeout=90_000
    )
    page.click("#stop")
    page.wait_for_function(
        "() => document.getElementById('status').textContent === 'stopped'", timeout=90_000
    )
    with service[0].client() as client:
        again = client.get(f"/jobs/{job_id}").json()
    assert again["status"] == "stopped" and again["attempts"] == stopped["attempts"] + 1
    assert errors == []


def test_a_page_without_the_token_shows_no_data(
    browser: Any, service: tuple[ServiceProcess, str]
) -> None:
    url, job_id = service[0].url, service[1]
    context = browser.new_context()
    page = context.new_page()
    for path in ("/", f"/job/{job_id}", "/?token=wrong"):
        response = page.goto(url + path)
        assert response is not None and response.status == 401
        assert "Log in" in page.inner_text("main")
        assert job_id not in page.content()
    assert page.request.get(f"{url}/jobs").status == 401
    assert context.cookies() == []
    context.close()
    assert httpx.get(f"{url}/jobs", timeout=10).status_code == 401


def test_a_bad_submit_shows_the_apis_message_by_its_field(
    logged_in: Any, service: tuple[ServiceProcess, str], figures: Path
) -> None:
    page, errors = logged_in
    page.goto(f"{service[0].url}/")
    page.click("#submit-box summary")
    page.fill('input[name="task"]', "FetchPsh-v4")
    page.click('#submit button[type="submit"]')
    task = page.locator('.field-error[data-for="task"]')
    task.filter(has_text="unknown task").wait_for(timeout=30_000)
    assert "did you mean FetchPush-v4" in task.inner_text()
    with service[0].client() as client:
        assert client.get("/jobs").json()["total"] == 1  # nothing stored
    page.fill('input[name="task"]', "FetchReach-v4")
    page.fill('input[name="steps"]', "0")
    page.fill('textarea[name="settings"]', "td3.gamma=2")
    page.click('#submit button[type="submit"]')
    steps = page.locator('.field-error[data-for="steps"]')
    steps.filter(has_text="steps:").wait_for(timeout=30_000)
    assert "greater than or equal to 1" in steps.inner_text()
    assert "td3.gamma" in page.inner_text('.field-error[data-for="settings"]')
    assert page.inner_text('.field-error[data-for="task"]') == ""
    page.screenshot(path=str(figures / "dashboard-submit.png"))
    # The browser reports each refused request itself; nothing else may be in the console.
    assert errors and all("status of 422" in e for e in errors), errors
    errors.clear()


def test_log_out_ends_the_session(logged_in: Any, service: tuple[ServiceProcess, str]) -> None:
    page, errors = logged_in
    page.goto(f"{service[0].url}/")
    assert errors == []
    page.click("#logout")
    page.locator("#login-message").wait_for(timeout=30_000)
    assert page.context.cookies() == []
    assert service[1] not in page.content()
