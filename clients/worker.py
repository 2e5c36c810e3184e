"""The simulator worker: runs the episode loop for a learner it reaches over Zenoh.

``shepherd worker --connect tcp/HOST:PORT --token-file job.token`` on any machine, or
spawned by the learner on this one (``shepherd train --workers N``): the same code. The
worker declares a liveliness token, sends an authenticated heartbeat every quarter lease,
and runs what it is assigned, one whole episode at a time, each sent back as soon as it
ends; an episode cut short by the worker's end is never sent.
"""

from __future__ import annotations

import argparse
import logging
import os
import queue
import signal
import socket
import sys
import threading
import time
from collections import OrderedDict
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any

from agent.config import ExplorationConfig
from agent.policy import PolicySnapshot
from agent.rollout import episode_seeds, run_episode
from service.transport.checks import RejectLog
from service.transport.keys import JobKeys, JobToken, check_endpoint, check_name, zenoh_config
from service.transport.messages import (
    LEARNER_GRACE_LEASES,
    POLICY_CACHE_SIZE,
    SUPERVISOR_CACHE_SIZE,
    Assign,
    EpisodeResult,
    Failure,
    Heartbeat,
    Stop,
)
from service.transport.wire import ProtocolError, decode, encode

if TYPE_CHECKING:
    from controllers.tasks import GymTask
    from supervisor.takeover import GuideSupervisor

log = logging.getLogger("shepherd.worker")


@dataclass
class WorkerStats:
    episodes: int = 0
    assignments: int = 0
    rejected: dict[str, int] = field(default_factory=dict)


class Worker:
    """One worker's state: its policies and supervisors by digest, its tasks by env id,
    its counters."""

    def __init__(self, session: Any, token: JobToken, worker_id: str) -> None:
        import zenoh

        self.session = session
        self.token = token
        self.worker_id = check_name(worker_id, "worker id")
        self.keys = JobKeys(token.job)
        self.rejects = RejectLog(log)
        self.stats = WorkerStats()
        self.policies: OrderedDict[str, PolicySnapshot] = OrderedDict()
        self.supervisors: OrderedDict[str, GuideSupervisor] = OrderedDict()
        self.tasks: dict[str, GymTask] = {}
        self.inbox: queue.Queue[tuple[str, bytes]] = queue.Queue()
        self.heartbeat_s = 1.25
        """A quarter of the lease; a learner with a shorter one shortens it."""
        self._out_key = self.keys.from_worker(self.worker_id)
        # Episodes are not dropped under congestion (Zenoh's default): each is work done.
        self._publisher = session.declare_publisher(
            self._out_key, congestion_control=zenoh.CongestionControl.BLOCK
        )

    def on_sample(self, sample: Any) -> None:
        """Zenoh's callback thread only queues; the main thread decodes and works."""
        self.inbox.put((str(sample.key_expr), sample.payload.to_bytes()))

    def send(self, message: EpisodeResult | Heartbeat | Failure) -> None:
        self._publisher.put(encode(self._out_key, self.token.secret, self.token.job, message))

    def heartbeat(self) -> None:
        self.send(Heartbeat(self.worker_id, self.stats.episodes))

    def receive(self, key: str, data: bytes) -> Assign | Stop | None:
        try:
            message = decode(key, self.token.secret, self.token.job, data)
        except ProtocolError as exc:
            self.rejects.reject(exc.reason, key, exc.detail)
            return None
        if isinstance(message, Assign | Stop):
            return message
        self.rejects.reject("unexpected", key, f"a {type(message).__name__} sent to a worker")
        return None

    def run(self, assign: Assign, stop: threading.Event) -> None:
        """Run an assignment's episodes in order, sending each whole one as it ends."""
        if assign.lease_s > 0:
            self.heartbeat_s = min(self.heartbeat_s, assign.lease_s / 4)
        if assign.policy is not None:
            self.policies[assign.policy_digest] = assign.policy
            while len(self.policies) > POLICY_CACHE_SIZE:
                self.policies.popitem(last=False)
        policy = self.policies.get(assign.policy_digest)
        if policy is None:
            log.error(
                "assignment %d names policy %s, which this worker does not hold",
                assign.request_id,
                assign.policy_digest,
            )
            return
        self.policies.move_to_end(assign.policy_digest)
        supervisor = None
        if assign.supervisor_digest is not None:
            supervisor = self._supervisor(assign)
            if supervisor is None:
                # Never unsupervised instead: the learner's stall clock gives the work to
                # another worker.
                log.error(
                    "assignment %d names supervisor %s, which this worker does not hold",
                    assign.request_id,
                    assign.supervisor_digest,
                )
                return
        task = self.tasks.get(assign.task)
        if task is None:
            # Imported here: the CLI builds its parser from this module, and gymnasium
            # is slow to import for commands that do not need it.
            from controllers.tasks import GymTask

            task = self.tasks[assign.task] = GymTask(assign.task)
        exploration = ExplorationConfig(**assign.exploration)
        self.stats.assignments += 1
        for i, episode_id in enumerate(assign.episode_ids):
            if stop.is_set():
                return
            if assign.kind == "train":
                reset_seed, rng = episode_seeds(assign.run_seed, episode_id)
                episode = run_episode(
                    task,
                    policy,
                    episode_id=episode_id,
                    reset_seed=reset_seed,
                    policy_version=assign.policy_version,
                    exploration=exploration,
                    rng=rng,
                    supervisor=supervisor,
                )
            else:
                episode = run_episode(
                    task,
                    policy,
                    episode_id=episode_id,
                    reset_seed=assign.reset_seeds[i],
                    policy_version=assign.policy_version,
                    supervisor=supervisor,
                )
            self.send(EpisodeResult(self.worker_id, assign.request_id, episode))
            self.stats.episodes += 1

    def _supervisor(self, assign: Assign) -> GuideSupervisor | None:
        """The assignment's supervisor: built from its spec once per digest, then reused
        (``run_episode`` resets it at the start of every episode)."""
        digest = assign.supervisor_digest
        assert digest is not None
        if assign.supervisor is not None:
            # Imported here, like the task: the guides pull in the simulators.
            from service.transport.supervisor_spec import build_supervisor
            from supervisor.estimators import estimator_kind

            self.supervisors[digest] = build_supervisor(assign.supervisor, assign.task)
            estimator_kind(assign.supervisor.estimator).prepare_worker()
            while len(self.supervisors) > SUPERVISOR_CACHE_SIZE:
                self.supervisors.popitem(last=False)
        supervisor = self.supervisors.get(digest)
        if supervisor is not None:
            self.supervisors.move_to_end(digest)
        return supervisor


class LearnerWatch:
    """Whether the job's learner is still there, from its liveliness token. A Stop can be
    lost (the learner killed, or its message dropped while a router restarts); without
    this a remote worker would then serve a finished job for ever."""

    def __init__(self, grace_s: float) -> None:
        self.grace_s = grace_s
        self.seen = False
        self._gone_since: float | None = None
        self._lock = threading.Lock()

    def on_sample(self, sample: Any) -> None:
        import zenoh

        with self._lock:
            if sample.kind == zenoh.SampleKind.PUT:
                if self._gone_since is not None:
                    log.info("the learner is back")
                self.seen, self._gone_since = True, None
            elif self._gone_since is None:
                log.info(
                    "the learner's token went away; ending in %.0f s unless it returns",
                    self.grace_s,
                )
                self._gone_since = time.monotonic()

    def heard(self) -> None:
        """A message from the learner: it is there, whatever its token last said."""
        with self._lock:
            if self._gone_since is not None:
                self._gone_since = time.monotonic()

    def gone_for(self) -> float:
        """Seconds the learner has been gone after it was seen; 0 while it is there."""
        with self._lock:
            if not self.seen or self._gone_since is None:
                return 0.0
            return time.monotonic() - self._gone_since

    def gone(self) -> bool:
        return self.gone_for() > self.grace_s


def _beat(worker: Worker, stop: threading.Event) -> None:
    """Heartbeats from their own thread, so that a long episode does not look like a
    dead worker; a stopped process (SIGSTOP) stops these too, and its lease runs out."""
    last = time.monotonic()
    # Short waits, so that a shorter period from the learner takes effect at once.
    while not stop.wait(min(0.1, worker.heartbeat_s)):
        if time.monotonic() - last < worker.heartbeat_s:
            continue
        last = time.monotonic()
        try:
            worker.heartbeat()
        except Exception as exc:  # a closing session; the main loop ends the worker
            log.debug("heartbeat failed: %s", exc)


def _orphaned(parent_pid: int | None) -> bool:
    return parent_pid is not None and os.getppid() != parent_pid


def _open(connect: list[str], lease_s: float, stop: threading.Event, parent_pid: int | None) -> Any:
    """A Zenoh session, retried every second until the learner or router answers: a worker
    may be started before its learner. Our own retries, not Zenoh's blocking ones, so that
    SIGTERM still ends a worker that is waiting."""
    import zenoh

    warned = False
    while not stop.is_set() and not _orphaned(parent_pid):
        try:
            return zenoh.open(zenoh_config("client", connect=connect, lease_s=lease_s))
        except zenoh.ZError as exc:
            if not warned:
                log.info("waiting for %s (%s)", ", ".join(connect), exc)
                warned = True
            stop.wait(1.0)
    return None


def serve(
    connect: list[str],
    token: JobToken,
    worker_id: str,
    stop: threading.Event,
    *,
    lease_s: float = 5.0,
    parent_pid: int | None = None,
) -> WorkerStats:
    """Serve the job until a ``Stop`` arrives, ``stop`` is set, or (for a worker spawned
    by a learner) the parent process is gone."""
    session = _open(connect, lease_s, stop, parent_pid)
    if session is None:
        return WorkerStats()
    with session:
        worker = Worker(session, token, worker_id)
        worker.heartbeat_s = lease_s / 4
        keys = worker.keys
        subscriptions = [
            session.declare_subscriber(keys.work(worker_id), worker.on_sample),
            session.declare_subscriber(keys.control, worker.on_sample),
        ]
        alive = session.liveliness().declare_token(keys.alive(worker_id))
        learner = LearnerWatch(LEARNER_GRACE_LEASES * lease_s)
        subscriptions.append(
            session.liveliness().declare_subscriber(keys.learner, learner.on_sample, history=True)
        )
        worker.heartbeat()
        beats = threading.Thread(target=_beat, args=(worker, stop), daemon=True, name="heartbeat")
        beats.start()
        log.info("worker %s serving job %s via %s", worker_id, token.job, ", ".join(connect))
        try:
            while not stop.is_set():
                if _orphaned(parent_pid):
                    log.info("the learner that spawned this worker is gone")
                    break
                if learner.gone():
                    log.info("the learner has been gone for %.0f s; ending", learner.gone_for())
                    break
                try:
                    key, data = worker.inbox.get(timeout=0.5)
                except queue.Empty:
                    continue
                message = worker.receive(key, data)
                if message is not None:
                    learner.heard()
                if isinstance(message, Stop):
                    log.info("the learner ended the job")
                    break
                if isinstance(message, Assign):
                    try:
                        worker.run(message, stop)
                    except Exception as exc:  # told to the learner, which fails the request
                        log.exception("assignment %d failed", message.request_id)
                        detail = f"{type(exc).__name__}: {exc}"
                        worker.send(Failure(worker.worker_id, message.request_id, detail))
        finally:
            stop.set()
            beats.join(timeout=lease_s)
            alive.undeclare()
            for sub in subscriptions:
                sub.undeclare()
    worker.stats.rejected = worker.rejects.snapshot()
    return worker.stats


def default_worker_id() -> str:
    host = "".join(c if c.isalnum() or c in "_-" else "-" for c in socket.gethostname())
    return f"{host[:40]}-{os.getpid()}"


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument(
        "--connect",
        action="append",
        required=True,
        metavar="ENDPOINT",
        help="the learner's or a Zenoh router's endpoint, e.g. tcp/10.0.0.5:7447 (repeatable)",
    )
    parser.add_argument(
        "--token-file", required=True, help="the job's token file (written by the learner)"
    )
    parser.add_argument("--worker-id", help="a unique name (default: HOSTNAME-PID)")
    parser.add_argument(
        "--lease",
        type=float,
        default=5.0,
        help="heartbeat every quarter of this many "
        "seconds (default 5; a learner with a shorter --worker-lease shortens it)",
    )
    parser.add_argument("--parent-pid", type=int, help=argparse.SUPPRESS)


def main_from_args(args: argparse.Namespace) -> int:
    """``shepherd worker``: bad input raises ``ValueError`` with one line naming it."""
    endpoints = [check_endpoint(e) for e in args.connect]
    token = JobToken.read(Path(args.token_file))
    worker_id = check_name(args.worker_id or default_worker_id(), "--worker-id")
    if args.lease <= 0:
        raise ValueError("--lease must be positive")
    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(name)s %(levelname)s %(message)s")
    stop = threading.Event()
    signal.signal(signal.SIGTERM, lambda *_: stop.set())
    started = time.monotonic()
    stats = serve(endpoints, token, worker_id, stop, lease_s=args.lease, parent_pid=args.parent_pid)
    log.info(
        "worker %s done: %d episodes in %d assignments over %.0f s; rejected %s",
        worker_id,
        stats.episodes,
        stats.assignments,
        time.monotonic() - started,
        stats.rejected or "none",
    )
    return 0


def main(argv: list[str] | None = None) -> int:
    """Entry point of a worker spawned by a learner: no CLI imports, so no torch."""
    parser = argparse.ArgumentParser(prog="shepherd worker")
    add_arguments(parser)
    try:
        return main_from_args(parser.parse_args(argv))
    except ValueError as exc:
        print(f"shepherd worker: error: {exc}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        return 130


if __name__ == "__main__":
    sys.exit(main())
