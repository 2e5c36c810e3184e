"""The service's Zenoh router for remote simulator workers (``shepherd serve --worker-listen``).

The router is ``shepherd router`` in a child process of the service: every job process
with workers connects to it over loopback, and remote ``shepherd worker --connect``
processes reach the jobs through it. A child rather than a session in the service's own
process, so that a fault in Zenoh cannot take the REST API down with it and the service
can restart it; the job processes' sessions and the workers reconnect on their own after
a restart (``tests/service/transport/test_zenoh_router.py``).
"""

from __future__ import annotations

import contextlib
import logging
import os
import re
import subprocess
import sys
import time
from collections.abc import Callable
from pathlib import Path

from agent.config import ConfigError
from service.transport.worker_pool import loopback

log = logging.getLogger("shepherd.router")
READY = "routing on"
"""What ``clients/router.py`` logs once its session is open."""
_RUST_SOURCE = re.compile(r" at /\S+?\.rs:\d+")


class RouterError(ConfigError):
    """The router did not start: an endpoint in use, or not of this machine."""


def local_endpoint(endpoint: str) -> str:
    """Where a process on this machine reaches a router listening on ``endpoint``."""
    return loopback(endpoint)


class SupervisedRouter:
    """Starts the router, restarts it when it exits, and stops it with the service."""

    def __init__(
        self,
        listen: tuple[str, ...],
        log_path: Path,
        preexec_fn: Callable[[], None] | None = None,
        start_timeout_s: float = 30.0,
    ) -> None:
        self.listen = listen
        self.log_path = log_path
        self.preexec_fn = preexec_fn
        self.start_timeout_s = start_timeout_s
        self.restarts = 0
        self._proc: subprocess.Popen[bytes] | None = None
        self._wanted = False

    @property
    def connect(self) -> str:
        """The endpoint job processes connect to."""
        return local_endpoint(self.listen[0])

    @property
    def pid(self) -> int | None:
        return None if self._proc is None else self._proc.pid

    def start(self) -> None:
        """Start it and wait until it routes; a router that cannot is a RouterError."""
        self._wanted = True
        self.log_path.parent.mkdir(parents=True, exist_ok=True)
        offset = self.log_path.stat().st_size if self.log_path.exists() else 0
        command = [sys.executable, "-m", "clients.router"]
        for endpoint in self.listen:
            command += ["--listen", endpoint]
        with open(self.log_path, "ab") as out:
            self._proc = subprocess.Popen(
                command,
                stdin=subprocess.DEVNULL,
                stdout=out,
                stderr=subprocess.STDOUT,
                env={**os.environ, "PYTHONUNBUFFERED": "1"},
                start_new_session=True,  # a Ctrl-C at the terminal is the service's to act on
                preexec_fn=self.preexec_fn,
            )
        deadline = time.monotonic() + self.start_timeout_s
        while READY not in self._log_since(offset):
            if self._proc.poll() is not None or time.monotonic() > deadline:
                self._halt()
                tail = [ln for ln in self._log_since(offset).splitlines() if ln.strip()][-1:]
                # Zenoh's errors name the Rust source lines they come from: of no use here.
                why = ": " + _RUST_SOURCE.sub("", tail[0]).strip() if tail else ""
                raise RouterError(
                    f"worker_listen: the workers' router on {', '.join(self.listen)} did not "
                    f"start{why} (see {self.log_path})"
                )
            time.sleep(0.05)

    def check(self) -> None:
        """Called by the job runner each tick: a router that exited is started again."""
        if not self._wanted or (self._proc is not None and self._proc.poll() is None):
            return
        code = None if self._proc is None else self._proc.returncode
        log.warning("the workers' router exited (code %s); starting it again", code)
        self.restarts += 1
        try:
            self.start()
        except RouterError as exc:  # its port taken meanwhile, say: tried again next tick
            log.error("%s", exc)

    def stop(self) -> None:
        self._wanted = False
        self._halt()

    def _halt(self) -> None:
        proc, self._proc = self._proc, None
        if proc is None or proc.poll() is not None:
            return
        proc.terminate()
        try:
            proc.wait(timeout=10)
        except subprocess.TimeoutExpired:
            proc.kill()
            with contextlib.suppress(subprocess.TimeoutExpired):
                proc.wait(timeout=10)

    def _log_since(self, offset: int) -> str:
        try:
            with open(self.log_path, "rb") as f:
                f.seek(offset)
                return f.read().decode(errors="replace")
        except FileNotFoundError:
            return ""
