"""``ZenohCollector``: the learner's side of collection on simulator workers over Zenoh.

It offers the verbs of ``LocalCollector`` (``submit``, ``evaluate``, ``close``), so the
training loop cannot tell them apart, and returns the same episodes for the same seed:
training episodes are seeded by (run seed, episode id) and test episodes by their pair,
wherever they run. It is made of three parts, and a thread that joins them: the
``Dispatcher`` (service/dispatch.py) holds every scheduling rule (windows, leases,
reassignment, bans) as a state machine; the ``ZenohLink`` (service/zenoh_link.py) owns
the Zenoh session and authenticates every frame; the ``WorkerPool``
(service/worker_pool.py) starts, watches and replaces the local worker processes. The
thread feeds the dispatcher what the link and the pool saw, with the time, and carries
out its decisions. A refused frame is counted and logged, never raised.
"""

from __future__ import annotations

import logging
import socket
import tempfile
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from agent.config import ConfigError, ExplorationConfig
from agent.episode import Episode
from agent.policy import PolicySnapshot
from agent.training import CollectorError
from controllers.tasks import fixed_test_seeds
from service.transport.checks import EpisodeDims
from service.transport.decisions import (
    Assignment,
    Decision,
    Rejected,
    RoundFinished,
    WorkerLost,
    WorkerReturned,
)
from service.transport.dispatch import Dispatcher, DispatchRules
from service.transport.keys import JobToken
from service.transport.link import JobTerms, ZenohLink
from service.transport.rounds import Round, evaluation_round, training_round
from service.transport.supervisor_spec import SupervisorSpec
from service.transport.worker_pool import WorkerPool
from service.transport.worker_status import WorkerSummary

__all__ = ["WorkerOptions", "ZenohCollector", "ZenohPending", "free_port"]
log = logging.getLogger("shepherd.collector")


@dataclass(frozen=True)
class WorkerOptions:
    """Where the workers come from and how long the learner waits for them."""

    local: int = 0
    """Worker processes to spawn on this machine, connected over loopback."""
    listen: tuple[str, ...] = ()
    """Endpoints the learner listens on (default: a free port on 127.0.0.1)."""
    connect: tuple[str, ...] = ()
    """Zenoh routers to connect to, for workers on other machines."""
    token_file: Path | None = None
    """The job token: read if it exists, written otherwise (default: in the run directory)."""
    lease_s: float = 5.0
    """A worker with work that is silent this long is lost, and its work reassigned."""
    stall_s: float = 120.0
    """A worker that holds work, heartbeats, but returns no episode this long is lost:
    alive, yet of no use (hung in its episode loop, or a buggy peer)."""
    timeout_s: float = 600.0
    """The longest wait for a request's episodes before the collector gives up."""
    start_timeout_s: float = 120.0
    """The longest wait for the local workers to announce themselves."""
    window: int = 2
    """Episodes a worker holds at once: one running, one queued behind it."""


@dataclass
class _Ticket:
    """A round handed to the dispatcher thread, and how it ended."""

    round: Round
    done: threading.Event = field(default_factory=threading.Event)
    result: list[Episode] | None = None
    error: str | None = None


@dataclass
class ZenohPending:
    """A request the workers are still running."""

    collector: ZenohCollector
    ticket: _Ticket

    def result(self) -> list[Episode]:
        return self.collector.wait(self.ticket)


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def _log_worker(d: WorkerLost | WorkerReturned) -> None:
    if isinstance(d, WorkerLost):
        log.warning(
            "worker %s lost (%s); %d unfinished episodes go to the others",
            d.worker_id,
            d.why,
            d.unfinished,
        )
    elif d.trusted:
        log.info("worker %s is back after losing its token", d.worker_id)
    else:
        log.info("worker %s is back, but it went silent once: it gets no work", d.worker_id)


def _open_token(token_file: Path) -> JobToken:
    """An existing token is reused: workers started for it (a resumed run) still fit."""
    try:
        token = JobToken.read(token_file) if token_file.exists() else JobToken.new()
    except ValueError as exc:
        raise ConfigError(str(exc)) from None
    if not token_file.exists():
        token.write(token_file)
    return token


class ZenohCollector:
    """Collection on simulator workers, with the verbs of ``LocalCollector``."""

    def __init__(
        self,
        task_id: str,
        run_seed: int,
        exploration: ExplorationConfig,
        dims: EpisodeDims,
        options: WorkerOptions,
        *,
        test_set_size: int = 100,
        episode_steps_hint: int | None = None,
        work_dir: Path | None = None,
        supervisor: SupervisorSpec | None = None,
        supervise_evaluation: bool = True,
    ) -> None:
        """With ``supervisor``, workers run every training episode under it, and the
        evaluation episodes too when ``supervise_evaluation`` (as ``LocalCollector``)."""
        self.task_id = task_id
        self.options = options
        self.test_seeds = fixed_test_seeds(test_set_size)
        self._tmp = None if work_dir is not None else tempfile.TemporaryDirectory("shepherd")
        self.work_dir = work_dir if work_dir is not None else Path(self._tmp.name)  # type: ignore[union-attr]
        self.work_dir.mkdir(parents=True, exist_ok=True)
        self.token_file = options.token_file or self.work_dir / "job.token"
        self.token = _open_token(self.token_file)
        self.listen = list(options.listen) or (
            [] if options.connect and not options.local else [f"tcp/127.0.0.1:{free_port()}"]
        )
        self.dispatcher = Dispatcher(
            DispatchRules(options.lease_s, options.stall_s, options.window),
            dims,
            supervisor_digest=None if supervisor is None else supervisor.digest(),
            supervise_evaluation=supervise_evaluation,
            episode_steps_hint=episode_steps_hint,
        )
        endpoints = self.listen[:1] or list(options.connect)
        self.pool = WorkerPool(
            self.token_file, endpoints, options.lease_s, self.work_dir, options.local
        )
        self._supervisor: SupervisorSpec | None = None  # None: the job's, in the link's terms
        self._tickets: dict[int, _Ticket] = {}
        self._next_request = 0
        self._lock = threading.Lock()
        self._closing = threading.Event()
        self._thread: threading.Thread | None = None
        self._fatal: str | None = None
        terms = JobTerms(task_id, run_seed, exploration.model_dump(), options.lease_s, supervisor)
        self.link = ZenohLink(self.token, terms, self.listen, list(options.connect))
        self.keys, self.rejects = self.link.keys, self.link.rejects
        try:
            self._start(options.local, options.start_timeout_s)
        except BaseException:
            self.close()
            raise

    def _start(self, local: int, timeout_s: float) -> None:
        self.link.declare()
        self._thread = threading.Thread(target=self._loop, daemon=True, name="dispatcher")
        self._thread.start()
        with self._lock:
            for _ in range(local):
                self.pool.spawn()
        if local:
            self.pool.wait_started(local, timeout_s, lambda: len(self.report().live_workers))

    # -- the verbs of a collector ---------------------------------------------------------

    def submit(self, policy: PolicySnapshot, first_episode_id: int, min_steps: int) -> ZenohPending:
        round_ = training_round(self._new_request_id(), policy, first_episode_id, min_steps)
        return ZenohPending(self, self._post(round_))

    def collect(
        self, policy: PolicySnapshot, first_episode_id: int, min_steps: int
    ) -> list[Episode]:
        return self.submit(policy, first_episode_id, min_steps).result()

    def evaluate(self, policy: PolicySnapshot, unsupervised: bool = False) -> list[Episode]:
        """The test set on the workers; ``unsupervised``: without the job's supervisor."""
        round_ = evaluation_round(
            self._new_request_id(), policy, self.test_seeds, unsupervised=unsupervised
        )
        return self.wait(self._post(round_))

    def wait(self, ticket: _Ticket) -> list[Episode]:
        deadline = time.monotonic() + self.options.timeout_s
        while not ticket.done.wait(timeout=0.5):
            if self._fatal is not None:
                raise CollectorError(self._fatal)
            if self._closing.is_set():
                raise CollectorError("the collector was closed")
            if time.monotonic() >= deadline:
                raise CollectorError(
                    f"workers gave {len(ticket.round.received)} episodes of request "
                    f"{ticket.round.request_id} within {self.options.timeout_s:.0f} s; live "
                    f"workers: {', '.join(self.report().live_workers) or 'none'}"
                )
        if ticket.error is not None:
            raise CollectorError(ticket.error)
        assert ticket.result is not None
        return ticket.result

    def close(self) -> None:
        """End the job for every worker, then stop local ones that do not exit."""
        if self._closing.is_set():
            return
        self._closing.set()
        self.link.send_stop()
        if self._thread is not None:
            self._thread.join(timeout=5)
        self.pool.stop()
        self.link.close()
        if self._tmp is not None:
            self._tmp.cleanup()

    def report(self) -> WorkerSummary:
        """Live and lost workers, and the frames refused or not needed, for display."""
        with self._lock:
            return self.dispatcher.summary(self.rejects.snapshot())

    def worker_pids(self) -> dict[str, int]:
        """The local worker processes, by worker id."""
        return self.pool.pids()

    # -- the dispatcher thread ------------------------------------------------------------

    def _new_request_id(self) -> int:
        with self._lock:
            self._next_request += 1
            return self._next_request

    def update_supervisor(self, spec: SupervisorSpec) -> None:
        """The supervisor of the rounds asked for from now on (an estimate updated online)."""
        self._supervisor = spec

    def _post(self, round_: Round) -> _Ticket:
        round_.supervisor = self._supervisor  # sent with each worker's first assignment of it
        ticket = _Ticket(round_)
        with self._lock:
            self._tickets[round_.request_id] = ticket
        self.link.events.put(("request", ticket))
        return ticket

    def _loop(self) -> None:
        last_process_check = 0.0
        while not self._closing.is_set():
            events = self.link.next_events(timeout_s=0.1)
            try:
                with self._lock:
                    for event in events:
                        self._handle(event)
                    now = time.monotonic()
                    if now - last_process_check > 0.5:
                        last_process_check = now
                        self._check_processes()
                    self._carry_out(self.dispatcher.tick(now))
            except Exception as exc:
                # A bug here must surface in the learner as an error, not as a hang.
                log.exception("the dispatcher failed")
                self._fatal = f"the collector's dispatcher failed: {type(exc).__name__}: {exc}"
                return

    def _handle(self, event: tuple[Any, ...]) -> None:
        kind = event[0]
        if kind == "request":
            self._carry_out(self.dispatcher.add_round(event[1].round))
        elif kind == "alive":
            worker_id = self.link.token_owner(event[1])
            # Workers leave because the job ended: not lost.
            if worker_id is not None and not self._closing.is_set():
                self._carry_out(self.dispatcher.token(worker_id, event[2]))
        elif kind == "sample":
            opened = self.link.open_frame(event[1], event[2])
            if opened is not None:
                worker_id, message = opened
                now = time.monotonic()
                self._carry_out(self.dispatcher.frame(event[1], worker_id, message, now))

    def _check_processes(self) -> None:
        """A local worker that exited is lost at once (no need to wait for its lease), and
        replaced while the respawn budget lasts."""
        if self._closing.is_set():
            return
        for worker_id, code in self.pool.reap():
            self._carry_out(self.dispatcher.process_exited(worker_id, code))
            self.pool.replace(worker_id, code)

    def _carry_out(self, decisions: list[Decision]) -> None:
        for d in decisions:
            if isinstance(d, Assignment):
                self.link.send(d)
            elif isinstance(d, Rejected):
                self.rejects.reject(d.reason, d.key, d.detail)
            elif isinstance(d, RoundFinished):
                ticket = self._tickets.pop(d.request_id)
                ticket.result, ticket.error = d.episodes, d.error
                ticket.done.set()
            else:
                _log_worker(d)
                if isinstance(d, WorkerLost) and d.banned:
                    self.pool.kill(d.worker_id)  # and the respawn check starts a fresh one
