"""A job's video: one test episode of its last checkpoint, filmed offscreen (a GIF).

It is rendered on demand, in a child process (``shepherd render``), the first time it is
asked for after each checkpoint, and kept in the run directory (``video.gif``, its
modification time that of the checkpoint it shows). On demand, because most jobs are
never watched and a film costs seconds of CPU that training would otherwise have; in a
child, because MuJoCo's OpenGL context binds a process to one GL platform, a driver
fault must not take the service down, and drawing must not hold the server's GIL. One
film is rendered at a time, service-wide; requests for a film being rendered wait for it.
"""

from __future__ import annotations

import asyncio
import os
import subprocess
import sys
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from fastapi import APIRouter, FastAPI, Request
from fastapi.responses import FileResponse

from agent.run_dir import RunFailure
from service.rest.deps import READ, ROUTE_CHECKS, JobId, SettingsDep, StoreDep
from service.rest.errors import PROBLEM, PROBLEMS, Problem, ProblemBody
from service.rest.public import job_or_404
from service.runner import run_dir_of

VIDEO_FILE = "video.gif"
RENDER_TIMEOUT_S = 300.0

_FAILURES: dict[int | str, dict[str, Any]] = {
    code: {"model": ProblemBody, "content": {PROBLEM: {}}, "description": what}
    for code, what in [
        (500, "Rendering failed"),
        (503, "Offscreen rendering is not available on the service's machine"),
        (504, "Rendering took too long"),
    ]
}

routes = APIRouter(prefix="/jobs", tags=["jobs"], responses=PROBLEMS, dependencies=ROUTE_CHECKS)


@dataclass
class _Renders:
    """The films being rendered: one at a time, and one lock per job."""

    slot: asyncio.Semaphore = field(default_factory=lambda: asyncio.Semaphore(1))
    jobs: dict[str, asyncio.Lock] = field(default_factory=dict)


def _renders(app: FastAPI) -> _Renders:
    # Made on the first request, in the server's event loop (nothing is built at import).
    renders = getattr(app.state, "video_renders", None)
    if renders is None:
        renders = app.state.video_renders = _Renders()
    return renders


@routes.get(
    "/{job_id}/video",
    dependencies=READ,
    response_class=FileResponse,
    responses={200: {"content": {"image/gif": {}}}, **_FAILURES},
)
async def job_video(
    job_id: JobId, request: Request, store: StoreDep, settings: SettingsDep
) -> FileResponse:
    """Test pair 0 run by the job's last checkpoint, without exploration noise, as an
    animated GIF (the guide's steps framed in orange). The first request after each
    checkpoint renders it (seconds); 409 before the first checkpoint."""
    job_or_404(store, job_id)
    run_dir = run_dir_of(settings.runs_root, job_id)
    checkpoint, video = run_dir / "checkpoint.pt", run_dir / VIDEO_FILE
    if not checkpoint.exists():
        raise Problem(409, f"job_id: job '{job_id}' has no checkpoint yet")
    renders = _renders(request.app)
    lock = renders.jobs.setdefault(job_id, asyncio.Lock())
    async with lock:
        shows = checkpoint.stat().st_mtime_ns
        if not video.exists() or video.stat().st_mtime_ns != shows:
            async with renders.slot:
                await _render(run_dir, video)
            # Marked with the checkpoint it started from; a newer one renders again.
            os.utime(video, ns=(shows, shows))
    return FileResponse(video, media_type="image/gif", headers={"Cache-Control": "no-cache"})


async def _render(run_dir: Path, video: Path) -> None:
    failure = run_dir / "video.failure.json"
    command = [sys.executable, "-m", "clients.cli", "render", str(run_dir), "-o", str(video)]
    proc = await asyncio.create_subprocess_exec(
        *command,
        "--failure-file",
        str(failure),
        stdin=subprocess.DEVNULL,
        stdout=subprocess.DEVNULL,
        stderr=subprocess.DEVNULL,
    )
    try:
        returncode = await asyncio.wait_for(proc.wait(), RENDER_TIMEOUT_S)
    except TimeoutError:
        proc.kill()
        await proc.wait()
        raise Problem(504, f"video: not rendered within {RENDER_TIMEOUT_S:.0f} s") from None
    if returncode == 0 and video.exists():
        return
    record = RunFailure.read(failure)
    failure.unlink(missing_ok=True)
    reason = record.reason if record is not None else f"exit status {returncode}"
    # A refused render (no offscreen OpenGL, a task MuJoCo does not simulate) is the
    # machine's limit; anything else is a fault.
    status = 503 if record is not None and record.kind == "user-error" else 500
    raise Problem(status, f"video: {reason}")
