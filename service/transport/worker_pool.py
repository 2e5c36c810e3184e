"""``WorkerPool``: the simulator workers a learner starts on its own machine.

Each is ``shepherd worker`` by another name (``python -m clients.worker``), connected over
loopback, so local workers run the same code path as remote ones. The pool starts them,
says which have exited, replaces those while its respawn budget lasts, kills the ones the
dispatcher banned, and stops them all when the job ends. What a worker's exit means for
its work is the dispatcher's business, not the pool's.
"""

from __future__ import annotations

import contextlib
import logging
import os
import subprocess
import sys
import time
from collections.abc import Callable
from pathlib import Path

from agent.training import CollectorError

log = logging.getLogger("shepherd.collector")
PROJECT_ROOT = Path(__file__).resolve().parents[2]  # service/transport/ -> the project


def loopback(endpoint: str) -> str:
    """Where a process on this machine reaches a peer listening on ``endpoint``."""
    proto, _, address = endpoint.partition("/")
    host, _, port = address.rpartition(":")
    if host in ("0.0.0.0", "[::]", ""):
        host = "127.0.0.1"
    return f"{proto}/{host}:{port}"


class WorkerPool:
    """Local worker processes of one job, by worker id."""

    def __init__(
        self, token_file: Path, endpoints: list[str], lease_s: float, log_dir: Path, size: int
    ) -> None:
        """Workers reach the learner at ``endpoints`` and log to ``log_dir``; up to three
        replacements per worker of ``size`` over the job."""
        self.token_file = token_file
        self.endpoints = endpoints
        self.lease_s = lease_s
        self.log_dir = log_dir
        self.procs: dict[str, subprocess.Popen[bytes]] = {}
        self.respawns_left = 3 * size
        self._spawned = 0

    def spawn(self) -> str:
        """Start one worker; its id is new to the job."""
        worker_id = f"local{self._spawned}-{os.getpid()}"
        self._spawned += 1
        command = [
            sys.executable,
            "-m",
            "clients.worker",
            "--token-file",
            str(self.token_file),
            "--worker-id",
            worker_id,
            "--lease",
            str(self.lease_s),
            "--parent-pid",
            str(os.getpid()),
        ]
        for endpoint in self.endpoints:
            command += ["--connect", loopback(endpoint)]
        env = dict(os.environ)
        env["PYTHONPATH"] = os.pathsep.join(
            [str(PROJECT_ROOT), *filter(None, [env.get("PYTHONPATH")])]
        )
        with open(self.log_path(worker_id), "ab") as out:
            self.procs[worker_id] = subprocess.Popen(
                command, stdout=out, stderr=subprocess.STDOUT, stdin=subprocess.DEVNULL, env=env
            )
        return worker_id

    def wait_started(self, count: int, timeout_s: float, live: Callable[[], int]) -> None:
        """Wait until ``live()`` says ``count`` workers are serving; raise if they are not
        within ``timeout_s``, or if one exited with no respawn left."""
        deadline = time.monotonic() + timeout_s
        while live() < count:
            exited = self.exited()
            if (exited and self.respawns_left <= 0) or time.monotonic() > deadline:
                logs = ", ".join(str(self.log_path(w)) for w in self.procs)
                raise CollectorError(
                    f"{count} local workers did not start within {timeout_s:.0f} s "
                    f"({len(exited)} exited); see {logs}"
                )
            time.sleep(0.1)

    def log_path(self, worker_id: str) -> Path:
        return self.log_dir / f"{worker_id}.log"

    def exited(self) -> list[str]:
        """Workers whose process has ended, still listed."""
        return [w for w, p in self.procs.items() if p.poll() is not None]

    def reap(self) -> list[tuple[str, int | None]]:
        """Forget the workers whose process ended, with their exit codes."""
        ended = [(w, self.procs.pop(w).returncode) for w in self.exited()]
        return ended

    def replace(self, worker_id: str, code: int | None) -> None:
        """Start a worker in place of one that exited, while the budget lasts."""
        if self.respawns_left <= 0:
            return
        self.respawns_left -= 1
        log.warning(
            "worker %s exited (code %s); starting %s in its place", worker_id, code, self.spawn()
        )

    def kill(self, worker_id: str) -> None:
        """Kill a running worker (a banned one); ``reap`` then sees it end."""
        proc = self.procs.get(worker_id)
        if proc is not None and proc.poll() is None:
            proc.kill()

    def pids(self) -> dict[str, int]:
        """The running workers' processes, by worker id."""
        return {wid: p.pid for wid, p in self.procs.items() if p.poll() is None}

    def stop(self, grace_s: float = 5.0) -> None:
        """Wait up to ``grace_s`` for the workers to end (told by the learner's Stop), then
        kill those that have not."""
        deadline = time.monotonic() + grace_s
        for proc in self.procs.values():
            with contextlib.suppress(subprocess.TimeoutExpired):
                proc.wait(timeout=max(0.1, deadline - time.monotonic()))
            if proc.poll() is None:
                proc.kill()
                proc.wait(timeout=5)
