"""The job store: one SQLite file in WAL mode, the service's only record of its jobs.

A job row holds its spec (a resolved ``TrainConfig`` as JSON), its status and, once it
has one, the pid of its ``shepherd train`` process. Metrics are not stored here: they
live in the job's run directory, where the training process writes them.

Every status change is one conditional ``UPDATE`` (``WHERE status = ...``), so the API
threads and the job runner never overwrite each other's decisions.
"""

from __future__ import annotations

import contextlib
import fcntl
import hashlib
import json
import os
import sqlite3
import threading
import time
import uuid
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any

STATUSES = ("queued", "running", "stopping", "succeeded", "failed", "stopped")
TERMINAL = frozenset({"succeeded", "failed", "stopped"})

_SCHEMA = """
CREATE TABLE IF NOT EXISTS jobs (
    seq INTEGER PRIMARY KEY AUTOINCREMENT,
    id TEXT NOT NULL UNIQUE,
    spec TEXT NOT NULL,
    spec_hash TEXT NOT NULL,
    idempotency_key TEXT UNIQUE,
    status TEXT NOT NULL,
    reason TEXT,
    pid INTEGER,
    attempts INTEGER NOT NULL DEFAULT 0,
    created_at REAL NOT NULL,
    started_at REAL,
    finished_at REAL,
    workers INTEGER NOT NULL DEFAULT 0,
    node TEXT
);
CREATE INDEX IF NOT EXISTS jobs_status ON jobs (status, seq);
"""
_MIGRATIONS = {
    "workers": "ALTER TABLE jobs ADD COLUMN workers INTEGER NOT NULL DEFAULT 0",
    "node": "ALTER TABLE jobs ADD COLUMN node TEXT",
}
"""Columns added after the first release, for stores made before them: the default is
what those jobs did (``workers`` 0: they collected in their own process; ``node`` NULL:
they ran on the service's machine)."""


class DataDirBusy(RuntimeError):
    """Another live service uses this data directory."""


@contextlib.contextmanager
def exclusive_data_dir(data_dir: Path) -> Iterator[None]:
    """Hold ``DATA_DIR/service.lock`` for as long as the service lives. A second service
    on the same directory would take the first one's running jobs for leftovers and kill
    them; the lock goes with the process that holds it, even when it is SIGKILLed."""
    data_dir.mkdir(parents=True, exist_ok=True)
    fd = os.open(data_dir / "service.lock", os.O_RDWR | os.O_CREAT, 0o600)
    try:
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            raise DataDirBusy(
                f"another shepherd service is using the data directory '{data_dir}'"
            ) from None
        yield
    finally:
        os.close(fd)


class IdempotencyConflict(Exception):
    """The idempotency key was used before with another spec."""

    def __init__(self, job_id: str) -> None:
        super().__init__(job_id)
        self.job_id = job_id


@dataclass(frozen=True)
class Job:
    id: str
    spec: dict[str, Any]
    status: str
    reason: str | None
    pid: int | None
    attempts: int
    created_at: float
    started_at: float | None
    finished_at: float | None
    idempotency_key: str | None
    workers: int = 0
    """Local simulator worker processes of the job (0: it collects in its own process)."""
    node: str | None = None
    """The Ray node its process runs on, or last ran on (``ip (node id)``); None on the
    service's own machine, or before a cluster placed it."""

    @property
    def terminal(self) -> bool:
        return self.status in TERMINAL


def spec_hash(spec: dict[str, Any], workers: int = 0) -> str:
    """Of the resolved spec, so ``{}`` and the same defaults spelled out are one spec; and
    of the job's workers, so a retry that asks for other workers is another request. With
    none, the hash is the spec's alone, as for jobs stored before jobs had workers."""
    request: dict[str, Any] = spec if workers == 0 else {"spec": spec, "workers": workers}
    return hashlib.sha256(json.dumps(request, sort_keys=True).encode()).hexdigest()


_ROWS_KEPT = 4096
"""Jobs the store keeps as last read; past that it forgets them all and reads again."""

_COLUMNS = (
    "id, spec, status, reason, pid, attempts, created_at, started_at, finished_at, "
    "idempotency_key, workers, node"
)


def _job(row: tuple[Any, ...]) -> Job:
    return Job(
        id=row[0],
        spec=json.loads(row[1]),
        status=row[2],
        reason=row[3],
        pid=row[4],
        attempts=row[5],
        created_at=row[6],
        started_at=row[7],
        finished_at=row[8],
        idempotency_key=row[9],
        workers=row[10],
        node=row[11],
    )


class JobStore:
    """Thread-safe access to the jobs table: writes on one connection under one lock; reads
    each on a connection of their own from a pool, which WAL lets read while one writes,
    so that a read never waits for a write's fsync."""

    def __init__(self, path: Path) -> None:
        self.path = Path(path)
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self._lock = threading.Lock()
        self._free: list[sqlite3.Connection] = []
        self._pool_lock = threading.Lock()  # not the write lock: reads do not wait for writes
        self._closed = False
        # Jobs as last read, each with the count of this store's writes when it was read: a
        # job asked for again before the next write is the same row (one service per data
        # directory, so every write to the file is this store's).
        self._writes = 0
        self._rows: dict[str, tuple[int, Job]] = {}
        # isolation_level=None: autocommit; each statement below is its own transaction,
        # and the multi-statement ones open theirs explicitly.
        self._db = sqlite3.connect(
            self.path, check_same_thread=False, isolation_level=None, timeout=10.0
        )
        with self._lock:
            self._db.execute("PRAGMA journal_mode=WAL")
            # FULL: a committed status survives even a power cut, not only a killed service.
            self._db.execute("PRAGMA synchronous=FULL")
            self._db.executescript(_SCHEMA)
            have = {r[1] for r in self._db.execute("PRAGMA table_info(jobs)")}
            for column, statement in _MIGRATIONS.items():
                if column not in have:
                    self._db.execute(statement)

    def close(self) -> None:
        with self._pool_lock:
            for reader in self._free:
                reader.close()
            self._free.clear()
            self._closed = True
        with self._lock:
            self._db.close()

    @contextlib.contextmanager
    def _reading(self) -> Iterator[sqlite3.Connection]:
        """A read connection of its own for the caller (one made if none is free, kept for
        the next read). Each read is its own transaction (autocommit), so it sees every
        write committed before it began."""
        with self._pool_lock:
            db = self._free.pop() if self._free else None
        if db is None:
            # Made by one thread, used by others in turn: one at a time, never shared.
            db = sqlite3.connect(
                self.path, check_same_thread=False, isolation_level=None, timeout=10.0
            )
            db.execute("PRAGMA query_only=1")
        try:
            yield db
        finally:
            with self._pool_lock:
                if self._closed:
                    db.close()
                else:
                    self._free.append(db)

    def journal_mode(self) -> str:
        with self._lock:
            return str(self._db.execute("PRAGMA journal_mode").fetchone()[0])

    def create(
        self, spec: dict[str, Any], idempotency_key: str | None = None, workers: int = 0
    ) -> tuple[Job, bool]:
        """Store a new queued job; returns it and whether it is new. With a key already
        used for the same spec and workers, the job made then; else IdempotencyConflict."""
        digest = spec_hash(spec, workers)
        job_id = "j" + uuid.uuid4().hex[:12]
        with self._lock:
            try:
                self._db.execute(
                    "INSERT INTO jobs (id, spec, spec_hash, idempotency_key, status, created_at,"
                    " workers) VALUES (?, ?, ?, ?, 'queued', ?, ?)",
                    (job_id, json.dumps(spec), digest, idempotency_key, time.time(), workers),
                )
                self._writes += 1
                return self._get(job_id), True
            except sqlite3.IntegrityError:
                # The key's UNIQUE constraint: whoever inserted first made the job.
                row = self._db.execute(
                    "SELECT id, spec_hash FROM jobs WHERE idempotency_key = ?", (idempotency_key,)
                ).fetchone()
                if row is None:
                    raise
                if row[1] != digest:
                    raise IdempotencyConflict(row[0]) from None
                return self._get(row[0]), False

    def _get(self, job_id: str) -> Job:
        row = self._db.execute(f"SELECT {_COLUMNS} FROM jobs WHERE id = ?", (job_id,)).fetchone()
        if row is None:
            raise KeyError(job_id)
        return _job(row)

    def get(self, job_id: str) -> Job | None:
        writes = self._writes  # before the read: a write during it makes the row stale
        hit = self._rows.get(job_id)
        if hit is not None and hit[0] == writes:
            return hit[1]
        with self._reading() as db:
            row = db.execute(f"SELECT {_COLUMNS} FROM jobs WHERE id = ?", (job_id,)).fetchone()
        if row is None:
            return None
        job = _job(row)
        if len(self._rows) >= _ROWS_KEPT:
            self._rows.clear()
        self._rows[job_id] = (writes, job)
        return job

    def page(
        self, status: str | None = None, limit: int = 50, offset: int = 0
    ) -> tuple[list[Job], int]:
        """Newest first; returns one page and the number of jobs that match."""
        where, args = ("WHERE status = ?", [status]) if status else ("", [])
        with self._reading() as db:
            db.execute("BEGIN")  # the count and the page of one snapshot
            try:
                total = db.execute(f"SELECT COUNT(*) FROM jobs {where}", args).fetchone()[0]
                rows = db.execute(
                    f"SELECT {_COLUMNS} FROM jobs {where} ORDER BY seq DESC LIMIT ? OFFSET ?",
                    [*args, limit, offset],
                ).fetchall()
            finally:
                db.execute("COMMIT")
        return [_job(r) for r in rows], int(total)

    def with_status(self, *statuses: str) -> list[Job]:
        """Oldest first: the order in which queued jobs are started."""
        marks = ", ".join("?" for _ in statuses)
        with self._lock:
            rows = self._db.execute(
                f"SELECT {_COLUMNS} FROM jobs WHERE status IN ({marks}) ORDER BY seq", statuses
            ).fetchall()
        return [_job(r) for r in rows]

    def counts(self) -> dict[str, int]:
        with self._lock:
            rows = self._db.execute("SELECT status, COUNT(*) FROM jobs GROUP BY status").fetchall()
        return {s: 0 for s in STATUSES} | {s: int(n) for s, n in rows}

    def transition(
        self, job_id: str, from_statuses: tuple[str, ...], to: str, **fields: Any
    ) -> bool:
        """Move a job to ``to`` if it is in one of ``from_statuses``; set ``fields`` too.
        Returns whether it moved (False: someone else moved it first)."""
        assert to in STATUSES
        if to in TERMINAL:
            fields.setdefault("finished_at", time.time())
        sets = ", ".join(["status = ?", *(f"{k} = ?" for k in fields)])
        marks = ", ".join("?" for _ in from_statuses)
        with self._lock:
            cur = self._db.execute(
                f"UPDATE jobs SET {sets} WHERE id = ? AND status IN ({marks})",
                [to, *fields.values(), job_id, *from_statuses],
            )
            self._writes += 1
        return cur.rowcount == 1

    def set_pid(self, job_id: str, pid: int | None, node: str | None = None) -> None:
        """The job's process, and the node it runs on (None: this machine)."""
        with self._lock:
            self._db.execute("UPDATE jobs SET pid = ?, node = ? WHERE id = ?", (pid, node, job_id))
            self._writes += 1

    def delete(self, job_id: str) -> bool:
        """Remove a terminal job's row; False if it is not (or no longer) terminal."""
        marks = ", ".join("?" for _ in TERMINAL)
        with self._lock:
            cur = self._db.execute(
                f"DELETE FROM jobs WHERE id = ? AND status IN ({marks})", (job_id, *TERMINAL)
            )
            self._writes += 1
        return cur.rowcount == 1
