"""``GET /jobs/{id}/video`` on a real server with a real finished job: rendered on the first
request in a child process, then served from the run directory; read auth like the job's
other routes; 409 before a checkpoint; and the job page's button that asks for it."""

from __future__ import annotations

from collections.abc import Iterator
from io import BytesIO

import pytest
from PIL import Image

from service.runner import run_dir_of
from tests.clients.test_export_eval import rendering_unavailable
from tests.service.live import TOKEN, ThreadServer, tiny_spec, wait_for


@pytest.fixture(scope="module")
def server(tmp_path_factory: pytest.TempPathFactory) -> Iterator[ThreadServer]:
    data = tmp_path_factory.mktemp("video") / "data"
    with ThreadServer(data, max_jobs=1) as s:
        yield s


def test_video_of_a_finished_job(server: ThreadServer) -> None:
    with server.client() as http:
        done = http.post("/jobs", json=tiny_spec()).json()
        # Queued behind the first (one job at a time) and stopped there: never checkpointed.
        never = http.post("/jobs", json=tiny_spec(seed=1)).json()
        assert http.post(f"/jobs/{never['id']}/stop").json()["status"] == "stopped"

        def ended() -> bool:
            return http.get(f"/jobs/{done['id']}").json()["status"] in ("succeeded", "failed")

        wait_for("the job to end", ended, 240)
        assert http.get(f"/jobs/{done['id']}").json()["status"] == "succeeded"
        refused = http.get(f"/jobs/{never['id']}/video")
        assert refused.status_code == 409 and "has no checkpoint yet" in refused.json()["detail"]
        assert http.get("/jobs/j000000000000/video").status_code == 404
        with server.client(token=None) as anonymous:
            assert anonymous.get(f"/jobs/{done['id']}/video").status_code == 401

        why = rendering_unavailable()
        first = http.get(f"/jobs/{done['id']}/video", timeout=300)
        if why is not None:
            assert first.status_code == 503 and "offscreen" in first.json()["detail"]
            pytest.skip(why)
        assert first.status_code == 200, first.text
        assert first.headers["content-type"] == "image/gif"
        with Image.open(BytesIO(first.content)) as gif:
            assert gif.format == "GIF" and gif.is_animated and gif.n_frames == 51

        run_dir = run_dir_of(server.settings.data_dir, done["id"])
        kept = run_dir / "video.gif"
        # Kept, marked with the checkpoint it shows; asked again, it is served, not redrawn
        # (a redraw replaces the file).
        assert kept.stat().st_mtime_ns == (run_dir / "checkpoint.pt").stat().st_mtime_ns
        inode = kept.stat().st_ino
        again = http.get(f"/jobs/{done['id']}/video", timeout=10)
        assert again.content == first.content and kept.stat().st_ino == inode

    with server.client(token=None) as browser:
        assert browser.get(f"/job/{done['id']}?token={TOKEN}").status_code == 303  # logged in
        page = browser.get(f"/job/{done['id']}").text
        assert 'id="video-show"' in page and 'id="video"' in page
        assert browser.get(f"/jobs/{done['id']}/video").content == first.content  # the cookie
