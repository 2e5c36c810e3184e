"""The worker summary as a record: the line the CLI prints, its JSON, and the rows of
``RUN_DIR/workers/status.json`` that the service reads."""

import os

from service.transport.worker_status import (
    StatusPublisher,
    WorkerRow,
    WorkerSummary,
    read_status,
    status_path,
)

SUMMARY = WorkerSummary(
    live_workers=["a"],
    lost_workers={"b": "silent for 5.5 s"},
    untrusted_workers=["b"],
    episodes_by_worker={"a": 4, "b": 1},
    rejected={"stale": 1, "auth": 2},
    discarded={"duplicate": 1},
)


class Collector:
    def report(self):
        return SUMMARY

    def worker_pids(self):
        return {"a": 1234}


def test_describe_is_the_line_train_prints():
    assert SUMMARY.describe() == (
        "workers: episodes {'a': 4, 'b': 1}; lost: b (silent for 5.5 s); "
        "rejected frames: 3 (auth 2, stale 1)"
    )
    assert WorkerSummary().describe() == "workers: episodes none; lost: none; rejected frames: 0"


def test_the_summary_round_trips_through_json():
    assert WorkerSummary.from_json(SUMMARY.to_json()) == SUMMARY


def test_rows_list_every_worker_heard_of():
    assert SUMMARY.rows({"a": 1234}) == [
        WorkerRow("a", live=True, episodes=4, pid=1234, lost=None),
        WorkerRow("b", live=False, episodes=1, pid=None, lost="silent for 5.5 s"),
    ]
    ended = SUMMARY.rows({}, ended=True)
    assert [(r.live, r.lost) for r in ended] == [(False, None), (False, "silent for 5.5 s")]
    assert WorkerSummary(episodes_by_worker={"c": 2}).rows({}, ended=True)[0].lost == (
        "the job ended"
    )


def test_the_status_file_keeps_the_rows_the_service_reads(tmp_path):
    path = status_path(tmp_path)
    publisher = StatusPublisher(Collector(), path, every_s=60).start()
    publisher.close()
    rows = read_status(path, os.getpid())
    assert rows == [
        {"worker_id": "a", "live": False, "episodes": 4, "pid": 1234, "lost": None},
        {"worker_id": "b", "live": False, "episodes": 1, "pid": None, "lost": "silent for 5.5 s"},
    ]
    assert [WorkerRow.from_json(r) for r in rows] == SUMMARY.rows({"a": 1234}, ended=True)
    assert read_status(path, os.getpid() + 1) == []  # another process's file says nothing
