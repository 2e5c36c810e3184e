"""The compare view, the RoA slice on a job's page, and the dashboard at scale, in a real
headless Chromium (Debian's, driven by playwright) against real servers.

Twenty stored jobs (the service's store and API, with metrics files as a run writes them,
one of them 300k env steps long) are compared and listed; a short real supervised
CartPoleGoal run and an unsupervised one, trained by a real ``shepherd serve``, show the
RoA slice on the first's page and not on the second's. Screenshots go to the test's
temporary folder, or to ``$SHEPHERD_SCREENSHOTS`` when set
(``SHEPHERD_SCREENSHOTS=docs/figures`` renews the README's)."""

from __future__ import annotations

import csv
import io
import json
import os
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import httpx
import numpy as np
import pytest

from service.runner import run_dir_of
from tests.service.live import REPO, TOKEN, ServiceProcess, ThreadServer, tiny_spec, wait_for
from tests.service.rest.stored_runs import store_job
from tests.service.rest.test_dashboard_browser import ARGS, CHROMIUM

PAGE_BUDGET_S = 10.0
"""The large job's page must draw all its curves within this (measured and printed)."""
BIG_STEPS, BIG_EVAL_EVERY, BIG_TRAIN_EVERY = 300_000, 1000, 50

pytestmark = pytest.mark.skipif(
    not Path(CHROMIUM).exists(), reason="needs Chromium (.ci/run installs Debian's)"
)


@pytest.fixture(scope="module")
def figures(tmp_path_factory: pytest.TempPathFactory) -> Path:
    chosen = os.environ.get("SHEPHERD_SCREENSHOTS")
    out = (REPO / chosen) if chosen else tmp_path_factory.mktemp("screenshots")
    out.mkdir(parents=True, exist_ok=True)
    return out


@pytest.fixture(scope="module")
def stored(
    tmp_path_factory: pytest.TempPathFactory,
) -> Iterator[tuple[ThreadServer, dict[str, Any]]]:
    """Twenty stored jobs: FetchReach linear and none, three seeds each, CartPoleGoal with
    the supervisor, two seeds; one FetchReach job of 300k env steps (300 evaluations,
    6000 rounds); and filler up to twenty. The service starts none of them."""
    with ThreadServer(tmp_path_factory.mktemp("compare") / "data", max_jobs=0) as server:
        small = {"steps": 20_000, "schedule.eval_every": 1000, "schedule.train_every": 500}
        jobs: dict[str, Any] = {"linear": [], "none": [], "supervised": [], "filler": []}
        for seed in range(3):
            for method, skill in (("linear", 1.3), ("none", 0.8)):
                spec = tiny_spec(method=method, seed=seed, **small)
                jobs[method].append(store_job(server, spec, "succeeded", skill))
        for seed in range(2):
            spec = tiny_spec(
                task="CartPoleGoal-v0", seed=seed, **{"supervisor.enabled": True}, **small
            )
            jobs["supervised"].append(store_job(server, spec, "succeeded", 1.0))
        big = tiny_spec(
            method="linear",
            seed=7,
            steps=BIG_STEPS,
            **{"schedule.eval_every": BIG_EVAL_EVERY, "schedule.train_every": BIG_TRAIN_EVERY},
        )
        jobs["big"] = store_job(server, big, "running", 1.0)
        while sum(len(v) if isinstance(v, list) else 1 for v in jobs.values()) < 20:
            seed = 10 + len(jobs["filler"])
            spec = tiny_spec(task="FetchPush-v4", seed=seed, steps=5000)
            jobs["filler"].append(store_job(server, spec, "queued", 0.5))
        yield server, jobs


@pytest.fixture(scope="module")
def browser() -> Iterator[Any]:
    from playwright.sync_api import sync_playwright

    with sync_playwright() as p:
        chromium = p.chromium.launch(executable_path=CHROMIUM, args=ARGS)
        yield chromium
        chromium.close()


def logged_in_page(browser: Any, url: str) -> tuple[Any, list[str]]:
    """A page of a new browser context that opened the login URL, and its console errors."""
    context = browser.new_context(viewport={"width": 1500, "height": 1000}, accept_downloads=True)
    page = context.new_page()
    errors: list[str] = []
    page.on("console", lambda m: errors.append(m.text) if m.type == "error" else None)
    page.on("pageerror", lambda e: errors.append(str(e)))
    page.goto(f"{url}/?token={TOKEN}")
    return page, errors


@pytest.fixture(scope="module")
def page(
    browser: Any, stored: tuple[ThreadServer, dict[str, Any]]
) -> Iterator[tuple[Any, list[str]]]:
    page, errors = logged_in_page(browser, stored[0].url)
    yield page, errors
    page.context.close()


def expected_band(
    server: ThreadServer, job_ids: list[str], metric: str, kind: str
) -> dict[int, tuple[float, float, int]]:
    """Mean, std and n by env step, computed here from the metrics files (the seeds of
    these jobs log at the same steps)."""
    by_step: dict[int, list[float]] = {}
    for job_id in job_ids:
        path = run_dir_of(server.settings.data_dir, job_id) / "metrics.jsonl"
        for row in map(json.loads, path.read_text().splitlines()):
            if row["kind"] == kind and metric in row:
                by_step.setdefault(row["env_steps"], []).append(row[metric])
    return {s: (float(np.mean(v)), float(np.std(v)), len(v)) for s, v in by_step.items()}


def download(page: Any, selector: str) -> list[dict[str, str]]:
    with page.expect_download() as info:
        page.click(selector)
    return list(csv.DictReader(io.StringIO(Path(info.value.path()).read_text())))


def test_compare_view_draws_a_band_for_two_seeds_and_its_csv_has_those_numbers(
    page: tuple[Any, list[str]], stored: tuple[ThreadServer, dict[str, Any]]
) -> None:
    browser_page, errors = page
    server, jobs = stored
    two = jobs["linear"][:2]
    browser_page.goto(f"{server.url}/compare?jobs={','.join(two)}")
    browser_page.wait_for_function("() => document.body.dataset.loaded === '1'", timeout=30_000)
    success = browser_page.locator("#compare-success_rate")
    assert success.locator("polygon.band").count() == 1
    assert success.locator("polyline.series").count() == 1
    assert success.get_attribute("data-points") == "20"  # the mean at 20 evaluations
    assert "(2 seeds)" in browser_page.inner_text("#legend")
    drawn = browser_page.evaluate("() => comparison.groups[0].curves.success_rate")
    rows = download(browser_page, "#csv")
    want = expected_band(server, two, "success_rate", "eval")
    got = {
        int(r["env_steps"]): (float(r["mean"]), float(r["std"]), int(r["n"]))
        for r in rows
        if r["metric"] == "success_rate"
    }
    assert got.keys() == want.keys() and len(got) == 20
    for step, (mean, std, n) in want.items():
        assert got[step][0] == pytest.approx(mean, abs=1e-12)
        assert got[step][1] == pytest.approx(std, abs=1e-12)
        assert got[step][2] == n == 2
    assert [got[s][0] for s in drawn["env_steps"]] == drawn["mean"]  # the CSV is what is drawn
    assert {r["group"] for r in rows} == {"FetchReach-v4 · linear · supervisor off"}
    bc = {int(r["env_steps"]) for r in rows if r["metric"] == "bc_loss"}
    assert bc == set(expected_band(server, two, "bc_loss", "train"))
    # One by one: a line a seed, no band, and the CSV a row per logged value.
    browser_page.check("#each")
    assert success.locator("polyline.series").count() == 2
    assert success.locator("polygon.band").count() == 0
    each = download(browser_page, "#csv")
    assert {r["job_id"] for r in each} == set(two)
    assert sum(r["metric"] == "success_rate" for r in each) == 40
    assert errors == []


def test_a_task_filter_groups_the_seeds_of_each_method(
    page: tuple[Any, list[str]], stored: tuple[ThreadServer, dict[str, Any]], figures: Path
) -> None:
    browser_page, errors = page
    server = stored[0]
    browser_page.goto(f"{server.url}/compare")
    browser_page.locator("#hint").wait_for(timeout=30_000)
    browser_page.select_option("#task", "CartPoleGoal-v0")
    browser_page.wait_for_url("**/compare?task=CartPoleGoal-v0")
    browser_page.wait_for_function("() => document.body.dataset.loaded === '1'", timeout=30_000)
    assert browser_page.locator("#groups tbody tr").count() == 1
    takeover = browser_page.locator("#compare-takeover_fraction")
    assert takeover.locator("polygon.band").count() == 1
    assert browser_page.locator("#compare-safety_violations_total polygon.band").count() == 1
    browser_page.select_option("#task", "FetchReach-v4")
    browser_page.wait_for_url("**/compare?task=FetchReach-v4")
    browser_page.wait_for_function("() => document.body.dataset.loaded === '1'", timeout=30_000)
    groups = browser_page.locator("#groups tbody tr")
    assert groups.count() == 2  # linear (three seeds and the long one), none (three seeds)
    assert browser_page.locator("#compare-success_rate polygon.band").count() == 2
    labels = browser_page.inner_text("#legend")
    assert (
        "linear · supervisor off (4 seeds)" in labels
        and "none · supervisor off (3 seeds)" in labels
    )
    assert errors == []


def test_screenshot_of_three_methods_compared(
    page: tuple[Any, list[str]], stored: tuple[ThreadServer, dict[str, Any]], figures: Path
) -> None:
    browser_page, errors = page
    server, jobs = stored
    chosen = jobs["linear"] + jobs["none"] + jobs["supervised"]
    browser_page.goto(f"{server.url}/compare?jobs={','.join(chosen)}")
    browser_page.wait_for_function("() => document.body.dataset.loaded === '1'", timeout=30_000)
    assert browser_page.locator("#compare-success_rate polygon.band").count() == 3
    browser_page.screenshot(path=str(figures / "dashboard-compare.png"), full_page=True)
    browser_page.check("#each")
    assert browser_page.locator("#compare-success_rate polyline.series").count() == 8
    browser_page.screenshot(path=str(figures / "dashboard-compare-seeds.png"), full_page=True)
    assert errors == []


def test_twenty_jobs_in_the_table_and_picked_ones_compared(
    page: tuple[Any, list[str]], stored: tuple[ThreadServer, dict[str, Any]]
) -> None:
    browser_page, errors = page
    server, jobs = stored
    started = time.monotonic()
    browser_page.goto(f"{server.url}/")
    browser_page.wait_for_function(
        "() => document.querySelectorAll('#jobs tbody tr').length === 20", timeout=30_000
    )
    print(f"\njobs table: 20 rows in {time.monotonic() - started:.2f} s")
    picked = jobs["none"][:2]
    for job_id in picked:
        browser_page.check(f'tr[data-job="{job_id}"] input.pick')
    # A picked job's row is drawn again when the job changes (a row logged): its box stays
    # ticked.
    metrics = run_dir_of(server.settings.data_dir, picked[0]) / "metrics.jsonl"
    last = [r for r in map(json.loads, metrics.read_text().splitlines()) if r["kind"] == "train"][
        -1
    ]
    with metrics.open("a") as f:
        f.write(json.dumps({**last, "env_steps": last["env_steps"] + 1}) + "\n")
    browser_page.wait_for_function(
        '([id, steps]) => document.querySelector(`tr[data-job="${id}"] td.env-steps`)'
        ".dataset.steps === String(steps)",
        arg=[picked[0], last["env_steps"] + 1],
        timeout=30_000,
    )
    for job_id in picked:
        assert browser_page.is_checked(f'tr[data-job="{job_id}"] input.pick')
    assert "2 jobs picked" in browser_page.inner_text("#compare-link")
    browser_page.click("#compare-link")
    browser_page.wait_for_url("**/compare?jobs=*")
    assert set(browser_page.url.split("jobs=")[1].split(",")) == set(picked)
    browser_page.wait_for_function("() => document.body.dataset.loaded === '1'", timeout=30_000)
    assert browser_page.locator("#compare-success_rate polygon.band").count() == 1
    assert errors == []


def test_the_300k_step_job_page_draws_within_its_budget(
    page: tuple[Any, list[str]], stored: tuple[ThreadServer, dict[str, Any]]
) -> None:
    browser_page, errors = page
    server, jobs = stored
    rounds, evals = BIG_STEPS // BIG_TRAIN_EVERY, BIG_STEPS // BIG_EVAL_EVERY
    started = time.monotonic()
    browser_page.goto(f"{server.url}/job/{jobs['big']}")
    browser_page.wait_for_function(
        "([rounds, evals]) => Number(document.getElementById('chart-success').dataset.points)"
        " === evals && Number(document.getElementById('chart-bc').dataset.points) === rounds",
        arg=[rounds, evals],
        timeout=120_000,
    )
    took = time.monotonic() - started
    print(f"\njob page of {BIG_STEPS} steps ({rounds} rounds, {evals} evaluations): {took:.2f} s")
    assert took < PAGE_BUDGET_S
    # Decimated for drawing: a few hundred vertices stand for the 6000 rounds.
    vertices = browser_page.evaluate(
        "() => document.querySelector('#chart-bc polyline.series').points.numberOfItems"
    )
    assert 100 < vertices <= 1000
    assert browser_page.locator("#roa").is_hidden()
    # Not lost: the API and the compare CSV have every row.
    with server.client() as client:
        csv_text = client.get(
            "/compare/curves.csv", params={"jobs": jobs["big"], "seeds": "each"}
        ).text
    assert sum(",bc_loss," in line for line in csv_text.splitlines()) == rounds
    # Compared with a short seed of its group: the band, too, is thinned for drawing only.
    started = time.monotonic()
    browser_page.goto(f"{server.url}/compare?jobs={jobs['big']},{jobs['linear'][0]}")
    browser_page.wait_for_function("() => document.body.dataset.loaded === '1'", timeout=60_000)
    print(f"compare view with it: {time.monotonic() - started:.2f} s")
    band = browser_page.locator("#compare-bc_loss polygon.band")
    assert band.count() == 1
    outline = browser_page.evaluate(
        "() => document.querySelector('#compare-bc_loss polygon.band').points.numberOfItems"
    )
    assert 100 < outline <= 2000
    drawn = browser_page.evaluate("() => comparison.groups[0].curves.bc_loss.env_steps.length")
    assert drawn == rounds  # every step of the 50-step grid, up to 300k
    assert errors == []


def test_compare_reads_need_the_token_and_bad_queries_say_what_is_wrong(
    stored: tuple[ThreadServer, dict[str, Any]],
) -> None:
    server, jobs = stored
    assert (
        httpx.get(f"{server.url}/compare/curves", params={"task": "FetchReach-v4"}).status_code
        == 401
    )
    page = httpx.get(f"{server.url}/compare")
    assert page.status_code == 401 and "Log in" in page.text
    with server.client() as client:
        for params, status, detail in (
            ({"jobs": "nope"}, 422, "query.jobs: String should match pattern"),
            ({"jobs": "j000000000000"}, 404, "query.jobs: no job 'j000000000000'"),
            ({"task": "FetchReach-v4", "seed": "1"}, 422, "query.seed: unknown query parameter"),
            ({"jobs": jobs["filler"][0], "seeds": "all"}, 422, "query.seeds: Input should be"),
        ):
            path = "/compare/curves.csv" if "seeds" in params else "/compare/curves"
            answer = client.get(path, params=params)
            assert (answer.status_code, answer.json()["detail"][: len(detail)]) == (status, detail)
        both = client.get("/compare/curves", params={"jobs": ",".join(jobs["none"])}).json()
        assert [g["label"] for g in both["groups"]] == ["FetchReach-v4 · none · supervisor off"]
        assert [j["seed"] for j in both["jobs"]] == [0, 1, 2]
        for params in ({}, {"task": "Nope-v0"}, {"jobs": jobs["filler"][0], "task": "Nope-v0"}):
            assert client.get("/compare/curves", params=params).json()["groups"] == []
        # RoA slices: a run of the model-based estimate before its first checkpoint; not one.
        early = client.get(f"/jobs/{jobs['supervised'][0]}/roa.png")
        assert early.status_code == 409 and "no checkpoint yet" in early.json()["detail"]
        other = client.get(f"/jobs/{jobs['filler'][0]}/roa.png")
        assert other.status_code == 409 and "not a supervised run" in other.json()["detail"]


def test_a_model_runs_page_before_its_first_checkpoint_asks_for_no_slice_or_film(
    page: tuple[Any, list[str]], stored: tuple[ThreadServer, dict[str, Any]]
) -> None:
    tab, errors = page
    server, jobs = stored
    asked: list[str] = []
    tab.on("request", lambda r: asked.append(r.url))
    tab.goto(f"{server.url}/job/{jobs['supervised'][0]}")
    status = tab.locator("#roa-status")
    status.filter(has_text="no checkpoint yet").wait_for(timeout=30_000)
    tab.click("#video-show")
    tab.locator("#video-note").filter(has_text="no checkpoint yet").wait_for(timeout=30_000)
    assert tab.is_disabled("#roa-redraw")
    assert [u for u in asked if "roa.png" in u or u.endswith("/video")] == []
    assert errors == []  # no 409, which the browser itself would log as an error


# A real supervised run and an unsupervised one, trained by shepherd serve.
FAST_SUPERVISOR = {
    "supervisor.starts": 4,
    "supervisor.check_samples": 30,
    "supervisor.conservatism_samples": 30,
}


@pytest.fixture(scope="module")
def trained(
    tmp_path_factory: pytest.TempPathFactory,
) -> Iterator[tuple[ServiceProcess, dict[str, str]]]:
    """``shepherd serve`` that trained two CartPoleGoal jobs of 500 steps: supervised (the
    model-based estimate, small calibration settings) and not; the cache is the test's."""
    root = tmp_path_factory.mktemp("roa")
    (root / "data").mkdir()
    with pytest.MonkeyPatch.context() as env:
        env.setenv("SHEPHERD_CACHE", str(root / "cache"))
        proc = ServiceProcess(root / "data", "--max-jobs", "1").start()
    try:
        ids = {}
        with proc.client() as client:
            for name, supervised in (("supervised", True), ("unsupervised", False)):
                spec = tiny_spec(
                    task="CartPoleGoal-v0",
                    steps=500,
                    **{
                        "schedule.eval_every": 250,
                        "schedule.checkpoint_every": 250,
                        "supervisor.enabled": supervised,
                        **FAST_SUPERVISOR,
                    },
                )
                ids[name] = client.post("/jobs", json={**spec, "workers": 0}).json()["id"]
            for job_id in ids.values():
                wait_for(
                    f"job {job_id} to succeed",
                    lambda j=job_id: client.get(f"/jobs/{j}").json()["status"] == "succeeded",
                    timeout_s=300,
                    every_s=1.0,
                )
        yield proc, ids
    finally:
        proc.stop()


def test_the_roa_slice_shows_on_a_supervised_runs_page_and_not_on_another(
    browser: Any, trained: tuple[ServiceProcess, dict[str, str]], figures: Path
) -> None:
    proc, ids = trained
    page, errors = logged_in_page(browser, proc.url)
    try:
        page.goto(f"{proc.url}/job/{ids['supervised']}")
        section = page.locator("#roa")
        section.wait_for(state="visible", timeout=30_000)
        started = time.monotonic()
        page.wait_for_function(
            "() => { const i = document.getElementById('roa-slice');"
            " return !i.hidden && i.complete && i.naturalWidth > 0; }",
            timeout=240_000,
        )
        print(f"\nRoA slice drawn in {time.monotonic() - started:.1f} s")
        assert page.inner_text("#roa-status") == ""
        section.screenshot(path=str(figures / "dashboard-roa.png"))
        run = run_dir_of(proc.data_dir, ids["supervised"])
        assert len(list((run / "dashboard").glob("roa-slice-*.png"))) == 1
        with proc.client() as client:
            again = client.get(f"/jobs/{ids['supervised']}/roa.png")
            assert again.status_code == 200 and again.content[:4] == b"\x89PNG"
            missing = client.get(f"/jobs/{ids['unsupervised']}/roa.png")
            assert missing.status_code == 409 and "not a supervised run" in missing.json()["detail"]
        page.goto(f"{proc.url}/job/{ids['unsupervised']}")
        page.wait_for_function(
            "() => document.getElementById('config').textContent.length > 0", timeout=30_000
        )
        assert page.locator("#roa").is_hidden()
        assert errors == []
    finally:
        page.context.close()
