"""Run inside a loopback cluster's namespace (``python -m tests.service.placement.
cluster_service_driver DATA ADDRESS``): ``shepherd serve --ray``, jobs submitted, one of
them stopped and resumed, all waited for; prints what happened as one JSON line for the
test to check. It decides nothing: the test asserts."""

from __future__ import annotations

import json
import sys
from pathlib import Path

from agent.run_dir import RunDirectory
from tests.service.live import ServiceProcess, tiny_spec, wait_for


def main(data: Path, address: str) -> None:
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


if __name__ == "__main__":
    main(Path(sys.argv[1]), sys.argv[2])
