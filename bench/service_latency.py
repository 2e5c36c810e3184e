"""The service under load: ``GET /jobs/{id}`` latency with concurrent clients while a job
trains, and a job's training rate under the service against plain ``shepherd train``.

Everything runs on this machine, on loopback: ``shepherd serve`` in its own process
(one job at a time), the clients in this one (asyncio + httpx), the job in a child of the
service, and the plain run as ``shepherd train`` with the same spec.

    python bench/service_latency.py                          # 50 clients x 40 requests
    python bench/service_latency.py --clients 20 --requests 20 --steps 2000

Printed: p50, p99 and max latency and the request rate under load; then the env steps per
second of each run's training rounds (evaluation excluded), a service job against plain
``shepherd train`` in ``--pairs`` pairs (alternately first), and the median pair's ratio,
``rate_ratio=X``.

Each client is one keep-alive HTTP/1.1 connection that sends its requests one after the
other, as a browser tab polling a job does. By default they are plain asyncio streams:
httpx's shared pool (``--client httpx``, what this bench used before) spends about 4 ms of
CPU per request on this machine, five times what the service spends answering it, so it
measured the clients more than the service.
"""

from __future__ import annotations

import argparse
import asyncio
import json
import os
import secrets
import signal
import socket
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

import httpx

REPO = Path(__file__).resolve().parents[1]


def spec(steps: int, seed: int) -> dict[str, Any]:
    """FetchReach at the paper's schedule and networks, evaluated only at the end."""
    return {
        "task": "FetchReach-v4",
        "steps": steps,
        "seed": seed,
        "schedule": {"eval_every": 10**9, "checkpoint_every": 10**9, "test_set_size": 1},
    }


def rate(rows: list[dict[str, Any]]) -> float:
    """Median env steps per second over the rounds that train (after learning starts)."""
    return statistics.median(
        r["steps_per_second"] for r in rows if r["kind"] == "train" and r["gradient_steps"] > 0
    )


def wait_for(what: str, check: Any, timeout_s: float = 600.0) -> Any:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        value = check()
        if value:
            return value
        time.sleep(0.2)
    raise SystemExit(f"gave up waiting for {what}")


async def hammer_raw(url: str, token: str, job_id: str, clients: int, requests: int) -> list[float]:
    """Each client a keep-alive connection of its own, one request after the other."""
    host, port = httpx.URL(url).host, httpx.URL(url).port
    request = (
        f"GET /jobs/{job_id} HTTP/1.1\r\nHost: {host}:{port}\r\n"
        f"Authorization: Bearer {token}\r\n\r\n"
    ).encode()
    latencies: list[float] = []

    async def one_client() -> None:
        reader, writer = await asyncio.open_connection(host, port)
        try:
            for _ in range(requests):
                started = time.perf_counter()
                writer.write(request)
                head = await reader.readuntil(b"\r\n\r\n")
                await reader.readexactly(_content_length(head))
                latencies.append(time.perf_counter() - started)
                if not head.startswith(b"HTTP/1.1 200 "):
                    raise RuntimeError(f"GET /jobs/{job_id}: {head.splitlines()[0].decode()}")
        finally:
            writer.close()

    await asyncio.gather(*(one_client() for _ in range(clients)))
    return latencies


def _content_length(head: bytes) -> int:
    for line in head.split(b"\r\n")[1:]:
        name, _, value = line.partition(b":")
        if name.strip().lower() == b"content-length":
            return int(value)
    raise RuntimeError("an answer without Content-Length")


async def hammer(url: str, token: str, job_id: str, clients: int, requests: int) -> list[float]:
    """Every client through one httpx.AsyncClient and its connection pool."""
    latencies: list[float] = []
    limits = httpx.Limits(max_connections=clients)
    headers = {"Authorization": f"Bearer {token}"}
    async with httpx.AsyncClient(base_url=url, headers=headers, limits=limits, timeout=60) as c:

        async def one_client() -> None:
            for _ in range(requests):
                started = time.perf_counter()
                response = await c.get(f"/jobs/{job_id}")
                latencies.append(time.perf_counter() - started)
                response.raise_for_status()

        await asyncio.gather(*(one_client() for _ in range(clients)))
    return latencies


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--clients", type=int, default=50)
    parser.add_argument("--requests", type=int, default=40, help="per client")
    parser.add_argument("--steps", type=int, default=4000, help="env steps of each run")
    parser.add_argument(
        "--pairs",
        type=int,
        default=3,
        help="service and plain runs, alternately first (a single pair's ratio moves by 0.2 "
        "on a shared machine); rate_ratio is the median pair's",
    )
    parser.add_argument(
        "--workers",
        type=int,
        default=None,
        help="the service job's local simulator workers (default: the service's own default)",
    )
    parser.add_argument(
        "--client",
        choices=("raw", "httpx"),
        default="raw",
        help="raw: asyncio streams, a connection per client (default); httpx: one shared "
        "AsyncClient",
    )
    args = parser.parse_args()

    env = {**os.environ, "PYTHONPATH": str(REPO)}
    token = secrets.token_urlsafe(16)
    with tempfile.TemporaryDirectory() as tmp, socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
        s.close()
        url = f"http://127.0.0.1:{port}"
        server = subprocess.Popen(
            [
                sys.executable,
                "-m",
                "clients.cli",
                "serve",
                "--port",
                str(port),
                "--data-dir",
                f"{tmp}/data",
                "--max-jobs",
                "1",
            ],
            env={**env, "SHEPHERD_TOKEN": token},
            stdout=subprocess.DEVNULL,
            stderr=subprocess.DEVNULL,
        )
        try:
            http = httpx.Client(base_url=url, headers={"Authorization": f"Bearer {token}"})

            def healthy() -> bool:
                try:
                    return http.get("/healthz").status_code == 200
                except httpx.TransportError:
                    return False

            wait_for("the service", healthy, 60)

            def job_rows(job_id: str) -> list[dict[str, Any]]:
                return list(http.get(f"/jobs/{job_id}/metrics").json()["rows"])

            def ended(job_id: str) -> bool:
                return http.get(f"/jobs/{job_id}").json()["status"] in ("succeeded", "failed")

            job_spec = spec(args.steps, 0)
            if args.workers is not None:
                job_spec["workers"] = args.workers

            def service_rate() -> float:
                """A job trains with nothing else asking: its rate under the service."""
                quiet = http.post("/jobs", json=job_spec).json()["id"]
                wait_for("the quiet job", lambda: ended(quiet))
                return rate(job_rows(quiet))

            # 1. The same spec under the service and by plain shepherd train, in pairs.
            pairs: list[tuple[float, float]] = []
            for i in range(args.pairs):
                if i % 2 == 0:
                    served = service_rate()
                    plain = plain_rate(env, args.steps, Path(tmp) / f"plain{i}")
                else:
                    plain = plain_rate(env, args.steps, Path(tmp) / f"plain{i}")
                    served = service_rate()
                pairs.append((served, plain))

            # 2. Another job trains while the clients ask for it.
            # Long enough to outlast the load; stopped after it.
            busy = http.post("/jobs", json=spec(100 * args.steps, 1)).json()["id"]
            wait_for("the busy job to train", lambda: len(job_rows(busy)) >= 2)
            started = time.perf_counter()
            load = hammer_raw if args.client == "raw" else hammer
            latencies = asyncio.run(load(url, token, busy, args.clients, args.requests))
            elapsed = time.perf_counter() - started
            still_training = not ended(busy)
            http.post(f"/jobs/{busy}/stop")
            wait_for(
                "the busy job to stop",
                lambda: ended(busy) or http.get(f"/jobs/{busy}").json()["status"] == "stopped",
            )
        finally:
            server.send_signal(signal.SIGTERM)
            server.wait(timeout=120)

        ms = sorted(1000 * x for x in latencies)
        p99 = ms[min(len(ms) - 1, int(0.99 * len(ms)))]
        print(
            f"GET /jobs/{{id}}: {len(ms)} requests from {args.clients} concurrent {args.client} "
            f"clients in "
            f"{elapsed:.1f} s ({len(ms) / elapsed:.0f}/s) while a job trained"
            f"{'' if still_training else ' (it ended during the load)'}"
        )
        print(f"latency p50 {statistics.median(ms):.1f} ms, p99 {p99:.1f} ms, max {ms[-1]:.1f} ms")
        print(f"p99_ms={p99:.1f}", flush=True)

    workers = "the service's default" if args.workers is None else f"{args.workers}"
    print(f"training rate (env steps/s), service job (workers: {workers}) against plain train:")
    for served, plain in pairs:
        print(f"  {served:.1f} against {plain:.1f}: {served / plain:.3f}")
    ratios = sorted(served / plain for served, plain in pairs)
    print(f"rate_ratio_range={ratios[0]:.3f}-{ratios[-1]:.3f}")
    print(f"rate_ratio={statistics.median(ratios):.3f}")


def plain_rate(env: dict[str, str], steps: int, run_dir: Path) -> float:
    """The service job's spec by plain ``shepherd train``: its training rate."""
    cmd = [sys.executable, "-m", "clients.cli", "train", "--no-progress", "--config", "-"]
    subprocess.run(
        [*cmd, "--run-dir", str(run_dir)],
        input=json.dumps(spec(steps, 0)).encode(),
        env=env,
        check=True,
        stdout=subprocess.DEVNULL,
    )
    rows = [json.loads(x) for x in (run_dir / "metrics.jsonl").read_text().splitlines()]
    return rate(rows)


if __name__ == "__main__":
    main()
