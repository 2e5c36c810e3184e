"""The job store's reads: each on a pooled connection of its own, a job read again before
the next write served as last read, and every write of the store seen by the next read."""

import threading

from service.store import JobStore


def test_a_read_after_each_kind_of_write_sees_it(tmp_path):
    store = JobStore(tmp_path / "jobs.sqlite")
    try:
        job, created = store.create({"steps": 1}, "key", 2)
        assert created and store.get(job.id) == job
        assert store.get(job.id) is store.get(job.id)  # no write between: the row as read
        assert store.transition(job.id, ("queued",), "running", attempts=1)
        assert (store.get(job.id).status, store.get(job.id).attempts) == ("running", 1)
        store.set_pid(job.id, 4321)
        assert store.get(job.id).pid == 4321
        assert not store.transition(job.id, ("queued",), "stopped")  # did not move
        assert store.get(job.id).status == "running"
        assert store.transition(job.id, ("running",), "failed", reason="why")
        assert (store.get(job.id).status, store.get(job.id).reason) == ("failed", "why")
        assert store.page() == ([store.get(job.id)], 1)
        assert store.delete(job.id)
        assert store.get(job.id) is None
        assert store.page() == ([], 0)
    finally:
        store.close()


def test_reads_from_many_threads_see_the_writes_of_another(tmp_path):
    store = JobStore(tmp_path / "jobs.sqlite")
    job, _ = store.create({"steps": 1})
    seen: list[str] = []
    moved = threading.Event()

    def reader() -> None:
        while not moved.is_set():
            store.get(job.id)
        seen.append(store.get(job.id).status)

    threads = [threading.Thread(target=reader) for _ in range(4)]
    for t in threads:
        t.start()
    assert store.transition(job.id, ("queued",), "stopped")
    moved.set()
    for t in threads:
        t.join(timeout=30)
    assert seen == ["stopped"] * 4
    store.close()
