"""A service killed with SIGKILL mid-job: its job process dies with it, and the restarted
service resumes the job from its last checkpoint with every metric row exactly once."""

import os
import signal
import subprocess
import sys

from agent.run_dir import RunDirectory
from service.runner import ensure_no_writer
from service.store import JobStore
from tests.service.live import ServiceProcess, child_env, tiny_spec, wait_for


def alive(pid):
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    with open(f"/proc/{pid}/stat") as f:
        return f.read().rsplit(")", 1)[1].split()[0] != "Z"


def test_sigkill_mid_job_then_restart_resumes_with_continuous_metrics(tmp_path):
    data = tmp_path / "data"
    service = ServiceProcess(data, "--max-jobs", "1").start()
    try:
        spec = tiny_spec(
            steps=1200, **{"schedule.checkpoint_every": 200, "schedule.eval_every": 400}
        )
        with service.client() as http:
            job = http.post("/jobs", json=spec).json()
            run = RunDirectory(data / "runs" / job["id"])

            def checkpointed_mid_run():
                progress = http.get(f"/jobs/{job['id']}").json()["progress"]
                return run.checkpoint_path.exists() and progress["env_steps"] < 1200

            wait_for("a checkpoint before the end", checkpointed_mid_run, every_s=0.05)
            listed = http.get("/workers").json()["workers"]
            (child,) = [w for w in listed if w["kind"] == "job-process"]
            simulators = [w for w in listed if w["kind"] == "simulator" and w["pid"]]
        service.kill()
        # PR_SET_PDEATHSIG: the job process dies with the service, writing nothing more;
        # its local simulator workers end once their parent is gone.
        wait_for("the job process to die with the service", lambda: not alive(child["pid"]), 30)
        for worker in simulators:
            wait_for("a worker to end with its job", lambda w=worker: not alive(w["pid"]), 30)
        before = run.read_metrics()
        at_kill = run.load_checkpoint()["counters"]["env_steps"]
        assert 0 < at_kill < 1200

        service.start()
        with service.client() as http:
            ended = wait_for(
                "the resumed job to end",
                lambda: (
                    (j := http.get(f"/jobs/{job['id']}").json())["status"]
                    in ("succeeded", "failed")
                    and j
                ),
            )
            assert ended["status"] == "succeeded", ended["reason"]
            assert ended["attempts"] == 2
            served = http.get(f"/jobs/{job['id']}/metrics").json()["rows"]
    finally:
        service.stop()

    after = run.read_metrics()
    assert served == after
    assert [r["env_steps"] for r in after if r["kind"] == "train"] == list(range(100, 1201, 100))
    assert [r["env_steps"] for r in after if r["kind"] == "eval"] == [400, 800, 1200]
    # What was stored up to the checkpoint is kept as it was, not lost or rewritten.
    kept = [r for r in before if r["env_steps"] <= at_kill]
    assert after[: len(kept)] == kept
    log = (data / "runs" / f"{job['id']}.log").read_text()
    assert f"resuming {run.path} at {at_kill} env steps" in log


def test_a_leftover_writer_of_a_run_dir_is_killed_before_a_resume(tmp_path):
    run_dir = tmp_path / "runs" / "j0123456789ab"
    stray = subprocess.Popen(
        [sys.executable, "-c", "import time; time.sleep(600)", "--resume", str(run_dir)]
    )
    bystander = subprocess.Popen([sys.executable, "-c", "import time; time.sleep(600)"])
    try:
        ensure_no_writer(bystander.pid, run_dir)  # another process under a reused pid
        assert bystander.poll() is None
        ensure_no_writer(stray.pid, run_dir)
        assert stray.wait(timeout=30) == -signal.SIGKILL
    finally:
        for p in (stray, bystander):
            p.kill()
            p.wait()


def test_sigterm_interrupts_jobs_and_the_next_start_resumes_them(tmp_path):
    data = tmp_path / "data"
    service = ServiceProcess(data, "--max-jobs", "1").start()
    try:
        with service.client() as http:
            job = http.post("/jobs", json=tiny_spec(steps=800)).json()
            run = RunDirectory(data / "runs" / job["id"])
            wait_for("a checkpoint", lambda: run.checkpoint_path.exists(), every_s=0.05)
            listed = http.get("/workers").json()["workers"]
            (child,) = [w for w in listed if w["kind"] == "job-process"]
        service.stop()
        assert not alive(child["pid"])
        store = JobStore(data / "jobs.sqlite")
        interrupted = store.get(job["id"])
        store.close()
        # Interrupted at its first checkpoint of 8: queued again, no process recorded.
        assert interrupted is not None
        assert (interrupted.status, interrupted.pid) == ("queued", None)
        service.start()
        with service.client() as http:
            ended = wait_for(
                "the resumed job to end",
                lambda: (
                    (j := http.get(f"/jobs/{job['id']}").json())["status"]
                    in ("succeeded", "failed")
                    and j
                ),
            )
        assert ended["status"] == "succeeded" and ended["attempts"] == 2
    finally:
        service.stop()
    rows = run.read_metrics()
    assert [r["env_steps"] for r in rows if r["kind"] == "train"] == list(range(100, 801, 100))


def test_a_second_service_on_the_same_data_dir_is_refused(tmp_path):
    data = tmp_path / "data"
    service = ServiceProcess(data, "--max-jobs", "0").start()
    try:
        second = subprocess.run(
            [sys.executable, "-m", "clients.cli", "serve", "--port", "0", "--data-dir", str(data)],
            env={**child_env(), "SHEPHERD_TOKEN": "x"},
            capture_output=True,
            text=True,
            timeout=120,
        )
        assert second.returncode == 2
        assert second.stderr.strip() == (
            f"shepherd: error: another shepherd service is using the data directory '{data}'"
        )
        with service.client() as http:
            assert http.get("/healthz").json()["status"] == "ok"
    finally:
        service.stop()
