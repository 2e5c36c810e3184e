"""Run inside a loopback cluster's namespace (``python -m tests.service.placement.
cluster_service_driver MODE DATA ADDRESS``): ``shepherd serve --ray``, then, by MODE,
``spread`` (jobs submitted, one of them stopped and resumed, all waited for) or
``node-loss`` (a job's node lost mid-run by SIGKILL of its raylet, and a new node added)
, ``restart`` (the service SIGKILLed mid-job and started again) or ``head-lost`` (the
head's GCS SIGKILLed mid-job);
prints what happened as one JSON line for the test to check. It asserts nothing of what
it reports: the test does."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path
from typing import Any

from agent.run_dir import RunDirectory
from tests.service.live import ServiceProcess, tiny_spec, wait_for


def spread(data: Path, address: str) -> None:
    service = ServiceProcess(data, "--ray", address).start()
    facts: dict[str, object] = {}
    try:
        with service.client() as http:
            jobs = [http.post("/jobs", json=tiny_spec(seed=s)).json()["id"] for s in range(3)]
            long = http.post(
                "/jobs",
                json=tiny_spec(seed=9, steps=2000, **{"schedule.checkpoint_every": 100}),
            ).json()["id"]
            run = RunDirectory(data / "runs" / long)

            def placed_and_checkpointed() -> bool:
                job = http.get(f"/jobs/{long}").json()
                return job["node"] is not None and run.checkpoint_path.exists()

            wait_for("the long job to checkpoint on a node", placed_and_checkpointed, 300)
            facts["workers"] = http.get("/workers").json()["workers"]
            assert http.post(f"/jobs/{long}/stop").status_code == 200
            stopped = wait_for(
                "the stop",
                lambda: (j := http.get(f"/jobs/{long}").json())["status"] == "stopped" and j,
                300,
            )
            facts["stopped_at"] = stopped["progress"]["env_steps"]
            assert http.post(f"/jobs/{long}/resume").status_code == 200

            def all_ended() -> list[dict[str, object]] | None:
                shown = [http.get(f"/jobs/{j}").json() for j in [*jobs, long]]
                return shown if all(j["status"] in ("succeeded", "failed") for j in shown) else None

            ended = wait_for("every job to end", all_ended, 500, every_s=1.0)
            facts["jobs"] = [
                {k: j[k] for k in ("id", "status", "reason", "node", "attempts")} for j in ended
            ]
            facts["rows"] = {
                j["id"]: [
                    [r["kind"], r["env_steps"]]
                    for r in RunDirectory(data / "runs" / j["id"]).read_metrics()
                ]
                for j in ended
            }
            facts["health"] = http.get("/healthz").json()
    finally:
        service.stop()
    print(json.dumps(facts))


def raylet_of(node: str) -> int:
    """The pid of the raylet of ``node`` (a job's ``node``: ``ip (node id's start)``)."""
    short = node.split("(")[1].rstrip(")")
    for entry in os.listdir("/proc"):
        if not entry.isdigit():
            continue
        try:
            argv = Path(f"/proc/{entry}/cmdline").read_bytes().split(b"\0")
        except OSError:
            continue
        if Path(argv[0].decode(errors="replace")).name == "raylet" and any(
            a.startswith(f"--node_id={short}".encode()) for a in argv
        ):
            return int(entry)
    raise LookupError(f"no raylet of node {node}")


def checkpointed_job(http: Any, data: Path, seed: int, steps: int) -> tuple[str, RunDirectory, str]:
    """A job submitted and waited for until it runs on a node and has a checkpoint: its
    id, its run directory and its node."""
    spec = tiny_spec(seed=seed, steps=steps, **{"schedule.checkpoint_every": 100})
    job = http.post("/jobs", json=spec).json()["id"]
    run = RunDirectory(data / "runs" / job)

    def placed_and_checkpointed() -> str | None:
        node = http.get(f"/jobs/{job}").json()["node"]
        return node if node is not None and run.checkpoint_path.exists() else None

    return job, run, wait_for("a checkpoint on a node", placed_and_checkpointed, 300)


def ended(http: Any, job: str, run: RunDirectory) -> dict[str, object]:
    """What the job ended as, and its metrics rows, once it ended."""

    def end() -> dict[str, Any] | None:
        shown = http.get(f"/jobs/{job}").json()
        return shown if shown["status"] in ("succeeded", "failed") else None

    last = wait_for("the job to end", end, 500, every_s=1.0)
    return {
        "job": {k: last[k] for k in ("status", "reason", "node", "attempts")},
        "rows": [[r["kind"], r["env_steps"]] for r in run.read_metrics()],
    }


def node_loss(data: Path, address: str) -> None:
    service = ServiceProcess(data, "--ray", address).start()
    facts: dict[str, object] = {}
    try:
        with service.client() as http:
            job, run, first = checkpointed_job(http, data, seed=5, steps=1500)
            os.kill(raylet_of(first), signal.SIGKILL)
            ray = str(Path(sys.executable).with_name("ray"))
            subprocess.run(
                [
                    *[ray, "start", "--address", address, "--num-cpus", "1"],
                    *["--node-ip-address", "127.0.0.1", "--disable-usage-stats"],
                    *["--object-store-memory", str(100 * 2**20)],
                ],
                check=True,
                capture_output=True,
            )
            facts = {"first_node": first, **ended(http, job, run)}
    finally:
        service.stop()
    print(json.dumps(facts))


def restart(data: Path, address: str) -> None:
    """The service SIGKILLed mid-job and started again on the same data directory."""
    service = ServiceProcess(data, "--ray", address).start()
    facts: dict[str, object] = {}
    try:
        with service.client() as http:
            job, run, _ = checkpointed_job(http, data, seed=6, steps=1500)
            facts["before"] = http.get(f"/jobs/{job}").json()["progress"]["env_steps"]
        service.kill()
        service = ServiceProcess(data, "--ray", address).start()
        with service.client() as http:
            facts.update(ended(http, job, run))
    finally:
        service.stop()
    print(json.dumps(facts))


def head_lost(data: Path, address: str) -> None:
    """The head's GCS SIGKILLed mid-job; the service asked past Ray's 60 s."""
    service = ServiceProcess(data, "--ray", address).start()
    facts: dict[str, object] = {}
    try:
        with service.client() as http:
            job, _, _ = checkpointed_job(http, data, seed=7, steps=3000)
            facts["before"] = http.get("/healthz").json()
            # This namespace's GCS only: /proc shows other tests' clusters too.
            here = os.readlink("/proc/self/ns/net")
            for entry in os.listdir("/proc"):
                try:
                    name = Path(f"/proc/{entry}/comm").read_text().strip()
                    ns = os.readlink(f"/proc/{entry}/ns/net")
                except OSError:
                    continue
                if name == "gcs_server" and ns == here:
                    os.kill(int(entry), signal.SIGKILL)
            facts["after"] = wait_for(
                "the health to say so",
                lambda: (h := http.get("/healthz").json())["status"] != "ok" and h,
                60,
            )
            facts["job_reason"] = http.get(f"/jobs/{job}").json()["reason"]
            time.sleep(75)  # past the 60 s after which Ray's driver would end the process
            facts["still"] = http.get("/healthz").json()["status"]
    finally:
        service.stop()
    print(json.dumps(facts))


if __name__ == "__main__":
    modes = {"spread": spread, "node-loss": node_loss, "restart": restart, "head-lost": head_lost}
    modes[sys.argv[1]](Path(sys.argv[2]), sys.argv[3])
