"""Real services on loopback for the tests: uvicorn in a thread, or ``shepherd serve`` in a
process that a test can SIGKILL. Every wait is bounded and fails with what it waited for."""

from __future__ import annotations

import os
import signal
import socket
import subprocess
import sys
import threading
import time
from pathlib import Path
from typing import Any

import httpx
import uvicorn

from service.rest import create_app
from service.settings import ServiceSettings
from tests.conftest import tiny_config

REPO = Path(__file__).resolve().parents[2]
TOKEN = "test-token-0123456789"


def child_env() -> dict[str, str]:
    """Job processes run ``python -m clients.cli``: they must import this checkout."""
    path = os.environ.get("PYTHONPATH", "")
    return {**os.environ, "PYTHONPATH": f"{REPO}{os.pathsep}{path}" if path else str(REPO)}


def tiny_spec(**overrides: Any) -> dict[str, Any]:
    """A job that trains for seconds: FetchReach, 200 steps, [32, 32] networks."""
    base = {
        "steps": 200,
        "schedule.eval_every": 100,
        "schedule.checkpoint_every": 100,
        "schedule.gradient_steps": 10,
        "schedule.test_set_size": 2,
        "replay.capacity": 5000,
    }
    return tiny_config(**(base | overrides)).model_dump(mode="json")


def wait_for(what: str, check: Any, timeout_s: float = 120.0, every_s: float = 0.2) -> Any:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        value = check()
        if value:
            return value
        time.sleep(every_s)
    raise AssertionError(f"gave up waiting for {what} after {timeout_s:.0f} s")


def auth(token: str = TOKEN) -> dict[str, str]:
    return {"Authorization": f"Bearer {token}"}


class ThreadServer:
    """``create_app`` served by uvicorn on a free loopback port, in a thread of this process."""

    def __init__(self, data_dir: Path, **settings: Any) -> None:
        self.settings = ServiceSettings.build(data_dir=data_dir, token=TOKEN, **settings)
        config = uvicorn.Config(
            create_app(self.settings), host="127.0.0.1", port=0, log_level="warning"
        )
        self.server = uvicorn.Server(config)
        self.thread = threading.Thread(target=self.server.run, daemon=True)

    def __enter__(self) -> ThreadServer:
        os.environ["PYTHONPATH"] = child_env()["PYTHONPATH"]
        self.thread.start()
        wait_for("the server to start", lambda: self.server.started, 60)
        port = self.server.servers[0].sockets[0].getsockname()[1]
        self.url = f"http://127.0.0.1:{port}"
        return self

    def __exit__(self, *_: object) -> None:
        self.server.should_exit = True
        self.thread.join(timeout=90)

    def client(self, token: str | None = TOKEN) -> httpx.Client:
        return httpx.Client(base_url=self.url, headers=auth(token) if token else {}, timeout=30.0)


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


class ServiceProcess:
    """``shepherd serve`` as a user starts it, in its own process."""

    def __init__(self, data_dir: Path, *args: str) -> None:
        self.data_dir = data_dir
        self.args = args
        self.proc: subprocess.Popen[bytes] | None = None

    def start(self) -> ServiceProcess:
        port = free_port()
        self.url = f"http://127.0.0.1:{port}"
        log = open(self.data_dir.parent / "serve.log", "ab")  # noqa: SIM115
        self.proc = subprocess.Popen(
            [
                sys.executable,
                "-m",
                "clients.cli",
                "serve",
                "--port",
                str(port),
                "--data-dir",
                str(self.data_dir),
                *self.args,
            ],
            env={**child_env(), "SHEPHERD_TOKEN": TOKEN},
            stdout=log,
            stderr=subprocess.STDOUT,
        )
        log.close()

        def healthy() -> bool:
            assert self.proc is not None and self.proc.poll() is None, "shepherd serve died"
            try:
                return httpx.get(f"{self.url}/healthz", timeout=2).status_code == 200
            except httpx.TransportError:
                return False

        wait_for("shepherd serve to answer", healthy, 60)
        return self

    def kill(self) -> None:
        assert self.proc is not None
        self.proc.send_signal(signal.SIGKILL)
        self.proc.wait(timeout=30)

    def stop(self) -> None:
        if self.proc is not None and self.proc.poll() is None:
            self.proc.send_signal(signal.SIGTERM)
            try:
                self.proc.wait(timeout=90)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait()

    def client(self) -> httpx.Client:
        return httpx.Client(base_url=self.url, headers=auth(), timeout=30.0)
