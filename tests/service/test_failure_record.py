"""A job process says why it failed in RUN_DIR/failure.json; the runner's reason is that
record, not a line scraped from the log."""

import pytest

from agent.run_dir import FAILURE_FILE, RunFailure
from clients.cli import main
from service.placement.process import LocalLauncher
from service.runner import JobProcesses, JobRunner, RunnerSettings, job_failure_reason, log_of
from service.store import JobStore
from tests.clients.test_cli import TINY
from tests.service.live import child_env, tiny_spec, wait_for


def test_each_ending_has_the_reason_the_service_reported_from_the_log():
    assert RunFailure("user-error", "unknown setting 'td3.gama'", 2).describe() == (
        "unknown setting 'td3.gama'"
    )
    diverged = RunFailure("diverged", "training diverged: critic_loss not finite", 1)
    assert diverged.describe() == "training diverged: critic_loss not finite"
    assert RunFailure("crashed", "MemoryError", 1).describe() == (
        "job process exited with status 1: MemoryError"
    )
    interrupted = RunFailure("interrupted", "interrupted; continue with 'x'", 130)
    assert interrupted.describe() == (
        "job process exited with status 130: shepherd: interrupted; continue with 'x'"
    )


def test_the_record_round_trips_and_a_foreign_file_is_none(tmp_path):
    path = tmp_path / "run" / FAILURE_FILE
    record = RunFailure("crashed", "RuntimeError: boom", 1)
    record.write(path)
    assert RunFailure.read(path) == record
    path.write_text('{"kind": "crashed", "reason": "x", "exit_status": 1}')  # no format
    assert RunFailure.read(path) is None
    RunFailure.clear(path)
    assert not path.exists() and RunFailure.read(path) is None


def test_the_runner_reads_the_record_not_the_log(tmp_path):
    run_dir, log = tmp_path / "runs" / "j1", tmp_path / "runs" / "j1.log"
    log.parent.mkdir(parents=True)
    log.write_text("shepherd: error: what the log says\n")
    # No record: the exit status, and the log pointed at, not read.
    assert job_failure_reason(run_dir, log, 2) == (
        f"job process exited with status 2 without a failure record; see {log}"
    )
    RunFailure("user-error", "what the record says", 2).write(run_dir / FAILURE_FILE)
    assert job_failure_reason(run_dir, log, 2) == "what the record says"
    assert job_failure_reason(run_dir, tmp_path / "none.log", -9) == "what the record says"
    RunFailure.clear(run_dir / FAILURE_FILE)
    assert job_failure_reason(run_dir, tmp_path / "none.log", -9) == "job process killed by SIGKILL"


def test_a_crashed_run_records_it_and_its_resume_clears_it(tmp_path, monkeypatch, capsys):
    import clients.cli.train as train_command

    run = tmp_path / "run"

    def crash(*_args, **_kwargs):
        raise RuntimeError("boom")

    monkeypatch.setattr(train_command, "_train_with_progress", crash)
    with pytest.raises(RuntimeError, match="boom"):
        main(["train", "--task", "FetchReach-v4", "--run-dir", str(run), *TINY])
    assert RunFailure.read(run / FAILURE_FILE) == RunFailure("crashed", "RuntimeError: boom", 1)
    monkeypatch.undo()
    assert main(["train", "--resume", str(run), "--no-progress"]) == 0
    assert not (run / FAILURE_FILE).exists()
    # A request refused before the run starts touches nothing of it.
    assert main(["train", "--resume", str(run), "--seed", "9"]) == 2
    assert not (run / FAILURE_FILE).exists()


def test_job_processes_that_fail_give_the_runner_their_records(tmp_path, monkeypatch):
    """Real ``shepherd train`` children: a setting the child refuses before its run starts
    (the store takes any spec; the API would have refused it), and a learning rate that
    makes the critics diverge in the first round that trains."""
    monkeypatch.setenv("PYTHONPATH", child_env()["PYTHONPATH"])
    data = tmp_path / "data"
    store = JobStore(data / "jobs.db")
    bad, _ = store.create({**tiny_spec(), "td3": {"gamma": 1.5}})
    nan, _ = store.create(
        tiny_spec(**{"td3.critic_lr": 1e30, "td3.actor_lr": 1e30, "schedule.learning_starts": 200})
    )
    runner = JobRunner(store, RunnerSettings(data, max_jobs=2, poll_seconds=0.2))
    runner.start()
    try:
        ended = [
            wait_for(job.id, lambda j=job: (s := store.get(j.id)) and s.terminal and s)
            for job in (bad, nan)
        ]
    finally:
        runner.shutdown()
    records = [RunFailure.read(data / "runs" / job.id / FAILURE_FILE) for job in (bad, nan)]
    refused, diverged = records
    assert refused is not None and (refused.kind, refused.exit_status) == ("user-error", 2)
    assert "td3.gamma" in refused.reason
    assert diverged is not None and (diverged.kind, diverged.exit_status) == ("diverged", 1)
    assert "critic_loss" in diverged.reason and "not finite" in diverged.reason
    for job, record in zip(ended, records, strict=True):
        assert (job.status, job.reason) == ("failed", record.describe())
        assert f"shepherd: error: {record.reason}" in log_of(data, job.id).read_text()
    # Queued again, the diverged run resumes, and how its last attempt ended is gone.
    processes = JobProcesses(runner.settings, None, LocalLauncher())
    cmd, _ = processes.command(ended[1])
    assert "--resume" in cmd and not (data / "runs" / nan.id / FAILURE_FILE).exists()
    store.close()
