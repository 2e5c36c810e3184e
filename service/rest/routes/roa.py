"""A supervised run's RoA slice with its takeovers, as ``shepherd roa estimate --run``
draws it, for the job page.

Drawn on demand by that command in a process of its own (the server does not wait on
it: the route awaits the process), with the run's own estimator settings, so the
estimate it draws is the one the run cached and used. The picture is kept in the run's
folder under the mtime of the run's checkpoint: the takeovers drawn are those up to the
last checkpoint, and a new checkpoint draws it anew. One drawing per job at a time.
"""

from __future__ import annotations

import asyncio
import os
import sys
from pathlib import Path
from typing import Any

from fastapi import APIRouter, FastAPI, Request, Response

from service.rest.deps import READ, ROUTE_CHECKS, JobId, StoreDep
from service.rest.errors import PROBLEMS, Problem
from service.rest.public import job_or_404
from service.runner import run_dir_of

DRAW_TIMEOUT_S = 600.0
"""A drawing that takes longer is given up (the estimate is cached by the run, so
drawing normally takes seconds; a cleared cache means estimating again)."""
FOLDER = "dashboard"
"""The run folder's subfolder that keeps the drawn slice."""

routes = APIRouter(prefix="/jobs", tags=["jobs"], responses=PROBLEMS, dependencies=ROUTE_CHECKS)


def has_roa_slice(spec: dict[str, Any]) -> bool:
    """A supervised run with the model-based estimate (a task with a model)."""
    supervisor = spec.get("supervisor") or {}
    return bool(supervisor.get("enabled")) and supervisor.get("estimator") == "model"


def roa_command(spec: dict[str, Any], run_dir: Path, out: Path) -> list[str]:
    """``shepherd roa estimate --run`` with the run's task and estimator settings."""
    s = spec["supervisor"]
    cmd = [sys.executable, "-m", "clients.cli", "roa", "estimate", "--task", spec["task"]]
    cmd += ["--run", str(run_dir), "-o", str(out), "--starts", str(s["starts"])]
    cmd += ["--lookahead", str(s["lookahead"])]
    # Each of the run's own: the estimate the run was supervised by, from the cache.
    cmd += ["--check-samples", str(s["check_samples"])]
    cmd += ["--conservatism-samples", str(s["conservatism_samples"])]
    return cmd


def _lock(app: FastAPI, job_id: str) -> asyncio.Lock:
    locks: dict[str, asyncio.Lock] | None = getattr(app.state, "roa_locks", None)
    if locks is None:
        locks = app.state.roa_locks = {}
    return locks.setdefault(job_id, asyncio.Lock())


async def draw(cmd: list[str], drawing: Path, out: Path) -> None:
    """Run ``cmd``, which writes ``drawing`` (the picture is then renamed into place, so a
    drawing cut short leaves none); a failure is a 500 naming its last line."""
    out.parent.mkdir(parents=True, exist_ok=True)
    proc = await asyncio.create_subprocess_exec(
        *cmd, stdout=asyncio.subprocess.PIPE, stderr=asyncio.subprocess.STDOUT
    )
    try:
        printed, _ = await asyncio.wait_for(proc.communicate(), DRAW_TIMEOUT_S)
    except TimeoutError:
        proc.kill()
        await proc.wait()
        raise Problem(
            500, f"job_id: drawing the RoA slice took over {DRAW_TIMEOUT_S:.0f} s"
        ) from None
    except asyncio.CancelledError:  # a cancelled request leaves no drawing running
        proc.kill()
        await proc.wait()
        raise
    if proc.returncode != 0 or not drawing.exists():
        lines = printed.decode(errors="replace").strip().splitlines() or ["no output"]
        raise Problem(500, f"job_id: drawing the RoA slice failed: {lines[-1]}")
    os.replace(drawing, out)


@routes.get(
    "/{job_id}/roa.png",
    dependencies=READ,
    responses={200: {"content": {"image/png": {}}}},
    response_class=Response,
)
async def job_roa_slice(job_id: JobId, request: Request, store: StoreDep) -> Response:
    """The run's RoA estimate, a 2-D slice, with the guide's paths and the run's
    takeovers, as of its last checkpoint (a supervised run of a task with a model)."""
    job = job_or_404(store, job_id)
    if not has_roa_slice(job.spec):
        # 409, as for the worker token of a job without workers: the job is there, and
        # what it is (its spec) has no slice.
        raise Problem(
            409,
            f"job_id: job '{job_id}' has no RoA slice: it is not a supervised run with the "
            "'model' estimator (a task with a model)",
        )
    run_dir = run_dir_of(request.app.state.settings.runs_root, job_id)
    try:
        version = (run_dir / "checkpoint.pt").stat().st_mtime_ns
    except FileNotFoundError:
        raise Problem(409, f"job_id: job '{job_id}' has no checkpoint yet") from None
    out = run_dir / FOLDER / f"roa-slice-{version}.png"
    async with _lock(request.app, job_id):
        if not out.exists():
            drawing = out.with_name(f".drawing-{version}.png")
            await draw(roa_command(job.spec, run_dir, drawing), drawing, out)
            for old in out.parent.glob("roa-slice-*.png"):
                if old != out:
                    old.unlink(missing_ok=True)
    body = await asyncio.to_thread(out.read_bytes)
    return Response(body, media_type="image/png", headers={"Cache-Control": "no-cache"})
