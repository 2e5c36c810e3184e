"""``GET /jobs/{id}/video`` on a real server with a real finished job: rendered on the first
request in a child process, then served from the run directory; read auth like the job's
other routes; 409 before a checkpoint, 503 with the reason where nothing draws; and the job
page's button in a real Chromium."""

from __future__ import annotations

import shutil
from collections.abc import Iterator
from io import BytesIO
from pathlib import Path

import pytest
from PIL import Image

from service.runner import run_dir_of
from tests.clients.test_export_eval import rendering_unavailable
from tests.service.live import TOKEN, ThreadServer, tiny_spec, wait_for

CHROMIUM = shutil.which("chromium") or "/usr/bin/chromium"


@pytest.fixture(scope="module")
def jobs(tmp_path_factory: pytest.TempPathFactory) -> Iterator[tuple[ThreadServer, str, str]]:
    """The server, a job that trained to its end, and one stopped before it started."""
    data = tmp_path_factory.mktemp("video") / "data"
    with ThreadServer(data, max_jobs=1) as server, server.client() as http:
        done = http.post("/jobs", json=tiny_spec()).json()["id"]
        # Queued behind the first (one job at a time) and stopped there: never checkpointed.
        never = http.post("/jobs", json=tiny_spec(seed=1)).json()["id"]
        assert http.post(f"/jobs/{never}/stop").json()["status"] == "stopped"

        def ended() -> bool:
            return http.get(f"/jobs/{done}").json()["status"] in ("succeeded", "failed")

        wait_for("the job to end", ended, 240)
        assert http.get(f"/jobs/{done}").json()["status"] == "succeeded"
        yield server, done, never


def test_video_is_rendered_once_per_checkpoint_and_served(
    jobs: tuple[ThreadServer, str, str], monkeypatch: pytest.MonkeyPatch
) -> None:
    server, done, never = jobs
    with server.client() as http:
        refused = http.get(f"/jobs/{never}/video")
        assert refused.status_code == 409 and "has no checkpoint yet" in refused.json()["detail"]
        assert http.get("/jobs/j000000000000/video").status_code == 404
        with server.client(token=None) as anonymous:
            assert anonymous.get(f"/jobs/{done}/video").status_code == 401

        why = rendering_unavailable()
        first = http.get(f"/jobs/{done}/video", timeout=300)
        if why is not None:
            assert first.status_code == 503 and "offscreen" in first.json()["detail"]
            pytest.skip(why)
        assert first.status_code == 200, first.text
        assert first.headers["content-type"] == "image/gif"
        with Image.open(BytesIO(first.content)) as gif:
            assert gif.format == "GIF" and gif.is_animated and gif.n_frames == 51

        run_dir = run_dir_of(server.settings.data_dir, done)
        kept = run_dir / "video.gif"
        # Kept, marked with the checkpoint it shows; asked again, it is served, not redrawn
        # (a redraw replaces the file).
        assert kept.stat().st_mtime_ns == (run_dir / "checkpoint.pt").stat().st_mtime_ns
        inode = kept.stat().st_ino
        again = http.get(f"/jobs/{done}/video", timeout=10)
        assert again.content == first.content and kept.stat().st_ino == inode

        # A backend that cannot draw offscreen: the child's reason, and nothing kept.
        kept.rename(run_dir / "video.kept")
        monkeypatch.setenv("MUJOCO_GL", "glfw")
        failed = http.get(f"/jobs/{done}/video", timeout=300)
        assert failed.status_code == 503
        assert failed.json()["detail"].startswith("video: MUJOCO_GL=glfw cannot draw")
        assert not kept.exists() and not (run_dir / "video.failure.json").exists()
        (run_dir / "video.kept").rename(kept)


@pytest.mark.skipif(not Path(CHROMIUM).exists(), reason="needs Chromium (.ci/run installs it)")
def test_job_page_shows_the_video_on_request(jobs: tuple[ThreadServer, str, str]) -> None:
    why = rendering_unavailable()
    if why is not None:
        pytest.skip(why)
    from playwright.sync_api import sync_playwright

    server, done, never = jobs
    with sync_playwright() as p:
        chromium = p.chromium.launch(executable_path=CHROMIUM, args=["--no-sandbox"])
        page = chromium.new_page()
        errors: list[str] = []
        page.on("console", lambda m: errors.append(m.text) if m.type == "error" else None)
        page.on("pageerror", lambda e: errors.append(str(e)))
        page.goto(f"{server.url}/job/{done}?token={TOKEN}")
        assert page.is_hidden("#video")
        page.click("#video-show")
        page.wait_for_function(
            "() => { const v = document.getElementById('video');"
            " return !v.hidden && v.complete && v.naturalWidth === 256; }",
            timeout=300_000,
        )
        assert "orange frames: the guide acted" in page.inner_text("#video-note")
        assert errors == []
        page.goto(f"{server.url}/job/{never}")
        page.click("#video-show")
        note = page.locator("#video-note")
        note.filter(has_text="no checkpoint yet").wait_for(timeout=30_000)
        # The page knows from the job's view, and asks for no film that is not there.
        assert errors == []
        chromium.close()


@pytest.mark.parametrize(
    ("task", "seconds"), [("CartPoleGoal-v0", 0.005 * 4), ("FetchReach-v4", 0.04)]
)
def test_a_film_plays_in_simulated_time(task: str, seconds: float) -> None:
    from controllers.offscreen import seconds_per_step
    from controllers.tasks import GymTask

    # CartPoleGoal has no dt: its model's timestep and its frame skip say the step's length.
    env = GymTask(task).env.unwrapped
    try:
        assert seconds_per_step(env, env.model) == pytest.approx(seconds)
    finally:
        env.close()
