"""Whole training runs on workers over Zenoh equal the local runs of the same seed, in the
paper's synchronous schedule and overlapped."""

import json

from service.runs.compose import start_run
from service.transport.collector import WorkerOptions
from tests.conftest import tiny_config

TIMING = {"wall_time", "steps_per_second", "train_seconds"}


def learning_rows(run_dir):
    rows = [json.loads(line) for line in (run_dir / "metrics.jsonl").read_text().splitlines()]
    return [{k: v for k, v in r.items() if k not in TIMING} for r in rows]


def test_a_run_on_workers_equals_the_local_run_of_the_same_seed(tmp_path):
    cfg = tiny_config(steps=300)
    local, _ = start_run(tmp_path / "local", cfg)
    local.train()
    local.close()
    remote, _ = start_run(tmp_path / "remote", cfg, workers=WorkerOptions(local=2, timeout_s=60))
    try:
        remote.train()
        report = remote.collector.report()  # type: ignore[attr-defined]
    finally:
        remote.close()
    assert learning_rows(tmp_path / "remote") == learning_rows(tmp_path / "local")
    assert sum(report.episodes_by_worker.values()) == 6 + 2 * 3  # 6 training + 2 evals of 3
    assert (tmp_path / "remote" / "workers" / "job.token").exists()


def test_an_overlapped_run_on_workers_equals_the_overlapped_local_run(tmp_path):
    cfg = tiny_config(steps=300, **{"schedule.overlap": True})
    local, _ = start_run(tmp_path / "local", cfg)  # ProcessCollector
    local.train()
    local.close()
    remote, _ = start_run(tmp_path / "remote", cfg, workers=WorkerOptions(local=1, timeout_s=60))
    try:
        remote.train()
    finally:
        remote.close()
    assert learning_rows(tmp_path / "remote") == learning_rows(tmp_path / "local")
