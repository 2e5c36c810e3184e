"""``ZenohCollector``: the learner's side of collection on simulator workers over Zenoh.

It offers the verbs of ``LocalCollector`` (``submit``, ``evaluate``, ``close``), so the
training loop cannot tell them apart, and returns the same episodes for the same seed:
training episodes are seeded by (run seed, episode id) and test episodes by their pair,
wherever they run. A dispatcher thread owns all state. It hands each live worker a
window of episode ids at a time (so a fast worker takes more), collects whole episodes,
and when a worker is lost (its liveliness token goes, its process exits, or it is silent
for a lease) it gives that worker's unfinished ids to the others and never trusts that
worker id again. An episode is stored once, by id; every frame is authenticated with
the job's secret and validated, and a refused one is counted and logged, never raised.
"""

from __future__ import annotations

import bisect
import contextlib
import logging
import os
import queue
import socket
import subprocess
import sys
import tempfile
import threading
import time
from collections import Counter, deque
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from agent.config import ConfigError, ExplorationConfig
from agent.episode import Episode
from agent.policy import PolicySnapshot
from controllers.tasks import fixed_test_seeds
from service.collection import CollectorError
from service.protocol import (
    POLICY_CACHE_SIZE,
    SUPERVISOR_CACHE_SIZE,
    Assign,
    EpisodeDims,
    EpisodeResult,
    Failure,
    Heartbeat,
    JobKeys,
    JobToken,
    ProtocolError,
    RejectLog,
    Stop,
    check_episode,
    decode,
    encode,
    policy_digest,
    zenoh_config,
)
from service.supervisor_spec import SupervisorSpec

log = logging.getLogger("shepherd.collector")
PROJECT_ROOT = Path(__file__).resolve().parents[1]
LEARNER = "learner"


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
class _Request:
    request_id: int
    kind: str
    policy: PolicySnapshot
    digest: str
    first_id: int = 0
    min_steps: int = 0
    reset_seeds: dict[int, int] = field(default_factory=dict)
    todo: list[int] = field(default_factory=list)
    next_id: int = 0
    in_flight: dict[int, str] = field(default_factory=dict)
    received: dict[int, Episode] = field(default_factory=dict)
    steps_received: int = 0
    done: threading.Event = field(default_factory=threading.Event)
    result: list[Episode] | None = None
    error: str | None = None


@dataclass
class _Worker:
    worker_id: str
    token_seen: bool = False
    authenticated: bool = False
    last_heard: float = 0.0
    last_progress: float = 0.0
    outstanding: set[tuple[int, int]] = field(default_factory=set)
    digests: deque[str] = field(default_factory=lambda: deque(maxlen=POLICY_CACHE_SIZE))
    supervisors: deque[str] = field(default_factory=lambda: deque(maxlen=SUPERVISOR_CACHE_SIZE))
    episodes: int = 0

    @property
    def live(self) -> bool:
        return self.token_seen and self.authenticated

    @property
    def load(self) -> int:
        return len(self.outstanding)


@dataclass
class ZenohPending:
    """A request the workers are still running."""

    collector: ZenohCollector
    request: _Request

    def result(self) -> list[Episode]:
        return self.collector.wait(self.request)


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def _loopback(endpoint: str) -> str:
    """Where a local worker reaches a learner listening on ``endpoint``."""
    proto, _, address = endpoint.partition("/")
    host, _, port = address.rpartition(":")
    if host in ("0.0.0.0", "[::]", ""):
        host = "127.0.0.1"
    return f"{proto}/{host}:{port}"


class ZenohCollector:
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
        import zenoh

        self.task_id = task_id
        self.supervisor = supervisor
        self.supervisor_digest = None if supervisor is None else supervisor.digest()
        self.supervise_evaluation = supervise_evaluation
        self.run_seed = run_seed
        self.exploration = exploration.model_dump()
        self.dims = dims
        self.options = options
        self.test_seeds = fixed_test_seeds(test_set_size)
        self._mean_len = float(episode_steps_hint or 50)
        self._len_count = 0
        self._tmp = None if work_dir is not None else tempfile.TemporaryDirectory("shepherd")
        self.work_dir = work_dir if work_dir is not None else Path(self._tmp.name)  # type: ignore[union-attr]
        self.work_dir.mkdir(parents=True, exist_ok=True)
        token_file = options.token_file or self.work_dir / "job.token"
        try:
            # An existing token is reused: workers started for it (a resumed run) still fit.
            self.token = JobToken.read(token_file) if token_file.exists() else JobToken.new()
        except ValueError as exc:
            raise ConfigError(str(exc)) from None
        if not token_file.exists():
            self.token.write(token_file)
        self.token_file = token_file
        self.keys = JobKeys(self.token.job)
        self.listen = list(options.listen) or (
            [] if options.connect and not options.local else [f"tcp/127.0.0.1:{free_port()}"]
        )
        self.rejects = RejectLog(log)
        self.discarded: Counter[str] = Counter()
        self._episodes_by_worker: Counter[str] = Counter()
        self._workers: dict[str, _Worker] = {}
        self._lost: dict[str, str] = {}
        """Every worker lost so far, with why."""
        self._banned: set[str] = set()
        """Workers lost by silence or exit: never trusted again, whatever they send."""
        self._stale: dict[str, set[tuple[int, int]]] = {}
        """The unfinished work of workers that left, refused if they come back with it."""
        self._requests: dict[int, _Request] = {}
        self._next_request = 0
        self._events: queue.Queue[tuple[Any, ...]] = queue.Queue()
        self._lock = threading.Lock()
        self._closing = threading.Event()
        self._procs: dict[str, subprocess.Popen[bytes]] = {}
        self._respawns_left = 3 * options.local
        self._spawned = 0
        self._fatal: str | None = None
        try:
            self._session = zenoh.open(
                zenoh_config(
                    "peer",
                    listen=self.listen,
                    connect=list(options.connect),
                    lease_s=options.lease_s,
                )
            )
        except zenoh.ZError as exc:  # a port in use, an address not of this machine
            where = ", ".join(self.listen + list(options.connect))
            raise ConfigError(f"cannot open the workers' Zenoh session on {where}: {exc}") from None
        try:
            self._subs = [
                self._session.declare_subscriber(self.keys.from_all, self._on_sample),
                self._session.liveliness().declare_subscriber(
                    self.keys.alive_all, self._on_alive, history=True
                ),
            ]
            self._learner_token = self._session.liveliness().declare_token(self.keys.learner)
            self._thread = threading.Thread(target=self._loop, daemon=True, name="dispatcher")
            self._thread.start()
            with self._lock:
                for _ in range(options.local):
                    self._spawn()
            if options.local:
                self._wait_for_workers(options.local, options.start_timeout_s)
        except BaseException:
            self.close()
            raise

    # -- the verbs of a collector ---------------------------------------------------------

    def submit(self, policy: PolicySnapshot, first_episode_id: int, min_steps: int) -> ZenohPending:
        request = _Request(
            self._new_request_id(), "train", policy, policy_digest(policy),
            first_id=first_episode_id, min_steps=min_steps, next_id=first_episode_id,
        )  # fmt: skip
        self._events.put(("request", request))
        return ZenohPending(self, request)

    def collect(
        self, policy: PolicySnapshot, first_episode_id: int, min_steps: int
    ) -> list[Episode]:
        return self.submit(policy, first_episode_id, min_steps).result()

    def evaluate(self, policy: PolicySnapshot) -> list[Episode]:
        seeds = {-1 - i: seed for i, seed in enumerate(self.test_seeds)}
        request = _Request(
            self._new_request_id(), "eval", policy, policy_digest(policy),
            reset_seeds=seeds, todo=sorted(seeds),
        )  # fmt: skip
        self._events.put(("request", request))
        return self.wait(request)

    def wait(self, request: _Request) -> list[Episode]:
        deadline = time.monotonic() + self.options.timeout_s
        while not request.done.wait(timeout=0.5):
            if self._fatal is not None:
                raise CollectorError(self._fatal)
            if self._closing.is_set():
                raise CollectorError("the collector was closed")
            if time.monotonic() >= deadline:
                report = self.report()
                raise CollectorError(
                    f"workers gave {len(request.received)} episodes of request "
                    f"{request.request_id} within {self.options.timeout_s:.0f} s; live workers: "
                    f"{', '.join(report['live_workers']) or 'none'}"
                )
        if request.error is not None:
            raise CollectorError(request.error)
        assert request.result is not None
        return request.result

    def close(self) -> None:
        """End the job for every worker, then stop local ones that do not exit."""
        if self._closing.is_set():
            return
        self._closing.set()
        with contextlib.suppress(Exception):
            self._session.put(
                self.keys.control,
                encode(self.keys.control, self.token.secret, self.token.job, Stop(LEARNER)),
            )
        thread = getattr(self, "_thread", None)
        if thread is not None:
            thread.join(timeout=5)
        deadline = time.monotonic() + 5
        for proc in self._procs.values():
            with contextlib.suppress(subprocess.TimeoutExpired):
                proc.wait(timeout=max(0.1, deadline - time.monotonic()))
            if proc.poll() is None:
                proc.kill()
                proc.wait(timeout=5)
        with contextlib.suppress(Exception):
            self._session.close()
        if self._tmp is not None:
            self._tmp.cleanup()

    def report(self) -> dict[str, Any]:
        """Live and lost workers, and the frames refused or not needed, for display."""
        with self._lock:
            return {
                "live_workers": sorted(w.worker_id for w in self._workers.values() if w.live),
                "lost_workers": dict(self._lost),
                "untrusted_workers": sorted(self._banned),
                "episodes_by_worker": dict(self._episodes_by_worker),
                "rejected": self.rejects.snapshot(),
                "discarded": dict(self.discarded),
            }

    def worker_pids(self) -> dict[str, int]:
        """The local worker processes, by worker id."""
        return {wid: p.pid for wid, p in self._procs.items() if p.poll() is None}

    # -- local worker processes -------------------------------------------------------------

    def _spawn(self) -> str:
        """A worker process on this machine: ``shepherd worker`` by another name, so local
        workers run the same code path as remote ones."""
        worker_id = f"local{self._spawned}-{os.getpid()}"
        self._spawned += 1
        endpoints = self.listen[:1] or list(self.options.connect)
        command = [sys.executable, "-m", "clients.worker", "--token-file", str(self.token_file),
                   "--worker-id", worker_id, "--lease", str(self.options.lease_s),
                   "--parent-pid", str(os.getpid())]  # fmt: skip
        for endpoint in endpoints:
            command += ["--connect", _loopback(endpoint)]
        env = dict(os.environ)
        env["PYTHONPATH"] = os.pathsep.join(
            [str(PROJECT_ROOT), *filter(None, [env.get("PYTHONPATH")])]
        )
        with open(self.work_dir / f"{worker_id}.log", "ab") as out:
            self._procs[worker_id] = subprocess.Popen(
                command, stdout=out, stderr=subprocess.STDOUT, stdin=subprocess.DEVNULL, env=env
            )
        return worker_id

    def _wait_for_workers(self, count: int, timeout_s: float) -> None:
        deadline = time.monotonic() + timeout_s
        while len(self.report()["live_workers"]) < count:
            exited = [w for w, p in self._procs.items() if p.poll() is not None]
            if (exited and self._respawns_left <= 0) or time.monotonic() > deadline:
                logs = ", ".join(str(self.work_dir / f"{w}.log") for w in self._procs)
                raise CollectorError(
                    f"{count} local workers did not start within {timeout_s:.0f} s "
                    f"({len(exited)} exited); see {logs}"
                )
            time.sleep(0.1)

    def _check_processes(self) -> None:
        """A local worker that exited is lost at once (no need to wait for its lease), and
        replaced while the respawn budget lasts."""
        for worker_id, proc in list(self._procs.items()):
            if proc.poll() is None or self._closing.is_set():
                continue
            del self._procs[worker_id]
            if worker_id in self._workers:
                self._lose(worker_id, f"process exited with code {proc.returncode}", ban=True)
            if self._respawns_left > 0:
                self._respawns_left -= 1
                log.warning("worker %s exited (code %s); starting %s in its place",
                            worker_id, proc.returncode, self._spawn())  # fmt: skip

    # -- the dispatcher thread ------------------------------------------------------------

    def _new_request_id(self) -> int:
        with self._lock:
            self._next_request += 1
            return self._next_request

    def _on_sample(self, sample: Any) -> None:
        self._events.put(("sample", str(sample.key_expr), sample.payload.to_bytes()))

    def _on_alive(self, sample: Any) -> None:
        import zenoh

        self._events.put(("alive", str(sample.key_expr), sample.kind == zenoh.SampleKind.PUT))

    def _loop(self) -> None:
        last_process_check = 0.0
        while not self._closing.is_set():
            try:
                events = [self._events.get(timeout=0.1)]
            except queue.Empty:
                events = []
            while len(events) < 256:
                try:
                    events.append(self._events.get_nowait())
                except queue.Empty:
                    break
            try:
                with self._lock:
                    for event in events:
                        self._handle(event)
                    now = time.monotonic()
                    if now - last_process_check > 0.5:
                        last_process_check = now
                        self._check_processes()
                    self._check_leases(now)
                    self._dispatch()
            except Exception as exc:
                # A bug here must surface in the learner as an error, not as a hang.
                log.exception("the dispatcher failed")
                self._fatal = f"the collector's dispatcher failed: {type(exc).__name__}: {exc}"
                return

    def _handle(self, event: tuple[Any, ...]) -> None:
        kind = event[0]
        if kind == "request":
            request: _Request = event[1]
            self._requests[request.request_id] = request
            self._maybe_finish(request)  # a round of 0 steps needs no episode
        elif kind == "alive":
            self._on_token(event[1], event[2])
        elif kind == "sample":
            self._on_frame(event[1], event[2])

    def _on_token(self, key: str, present: bool) -> None:
        if self._closing.is_set():
            return  # workers leave because the job ended: not lost
        worker_id = self.keys.worker_of(key, "worker")
        if worker_id is None:
            return
        if worker_id in self._banned:
            if present:
                log.info("worker %s is back, but it went silent once: it gets no work", worker_id)
            return
        if present:
            if worker_id in self._lost and worker_id not in self._workers:
                # A router restart or a network cut takes tokens away without any fault of
                # the worker's: it gets new work, and its old work stays with the others.
                log.info("worker %s is back after losing its token", worker_id)
            self._workers.setdefault(worker_id, _Worker(worker_id)).token_seen = True
        elif worker_id in self._workers:
            self._lose(worker_id, "its liveliness token went away", ban=False)

    def _on_frame(self, key: str, data: bytes) -> None:
        worker_id = self.keys.worker_of(key, "from")
        if worker_id is None:
            self.rejects.reject("malformed", key, "not a worker's key")
            return
        try:
            message = decode(key, self.token.secret, self.token.job, data)
        except ProtocolError as exc:
            self.rejects.reject(exc.reason, key, exc.detail)
            return
        if message.sender != worker_id:
            self.rejects.reject("invalid", key, f"sender {message.sender!r} on another's key")
            return
        if worker_id in self._banned:
            self.rejects.reject("lost", key, f"worker {worker_id} went silent; it is not trusted")
            return
        if isinstance(message, Heartbeat):
            beating = self._workers.setdefault(worker_id, _Worker(worker_id))
            beating.authenticated = True
            beating.last_heard = time.monotonic()
        elif isinstance(message, EpisodeResult):
            worker = self._workers.get(worker_id)
            if worker is None or not worker.live:
                self.rejects.reject("unassigned", key, f"an episode from unknown {worker_id}")
                return
            worker.last_heard = worker.last_progress = time.monotonic()
            if (message.request_id, message.episode.episode_id) in self._stale.get(worker_id, ()):
                self.rejects.reject("stale", key, "work given to others when this worker left")
                return
            self._accept(key, worker, message)
        elif isinstance(message, Failure) and worker_id in self._workers:
            self._fail(message)
        else:
            self.rejects.reject("invalid", key, f"a {type(message).__name__} from a worker")

    def _accept(self, key: str, worker: _Worker, message: EpisodeResult) -> None:
        episode = message.episode
        request = self._requests.get(message.request_id)
        eid = episode.episode_id
        if request is None:
            self.discarded["after its request ended"] += 1
            worker.outstanding.discard((message.request_id, eid))
            return
        if eid in request.received:
            self.discarded["duplicate"] += 1
            return
        if eid not in request.in_flight and eid not in request.todo:
            self.rejects.reject("unassigned", key, f"episode {eid} was not asked of anyone")
            return
        try:
            if episode.policy_version != request.policy.version:
                raise ProtocolError("invalid", f"policy version {episode.policy_version}")
            check_episode(episode, self.dims)
        except ProtocolError as exc:
            self.rejects.reject(exc.reason, key, exc.detail)
            return
        holder = request.in_flight.pop(eid, None)
        if holder is None:
            request.todo.remove(eid)
        elif holder in self._workers:
            self._workers[holder].outstanding.discard((request.request_id, eid))
        request.received[eid] = episode
        request.steps_received += len(episode)
        worker.episodes += 1
        self._episodes_by_worker[worker.worker_id] += 1
        if request.kind == "train":
            self._len_count += 1
            self._mean_len += (len(episode) - self._mean_len) / self._len_count
        self._maybe_finish(request)

    def _maybe_finish(self, request: _Request) -> None:
        if request.kind == "eval":
            if len(request.received) < len(request.reset_seeds):
                return
            episodes = [request.received[-1 - i] for i in range(len(request.reset_seeds))]
        else:
            # The shortest run of ids from the first that reaches min_steps: exactly the
            # episodes LocalCollector would return; any later ones are not needed.
            episodes, steps, eid = [], 0, request.first_id
            while steps < request.min_steps and eid in request.received:
                episodes.append(request.received[eid])
                steps += len(request.received[eid])
                eid += 1
            if steps < request.min_steps:
                return
        for eid, holder in request.in_flight.items():
            if holder in self._workers:
                self._workers[holder].outstanding.discard((request.request_id, eid))
        del self._requests[request.request_id]
        request.result = episodes
        request.done.set()

    def _fail(self, failure: Failure) -> None:
        request = self._requests.pop(failure.request_id, None)
        if request is None:
            return
        for eid, holder in request.in_flight.items():
            if holder in self._workers:
                self._workers[holder].outstanding.discard((request.request_id, eid))
        request.error = f"worker {failure.sender} could not run its episodes: {failure.detail}"
        request.done.set()

    def _issue(self, request: _Request) -> None:
        """New training ids, as many as the round still needs by the mean episode length."""
        length = max(1.0, self._mean_len)
        while (
            request.steps_received + length * (len(request.todo) + len(request.in_flight))
            < request.min_steps
        ):
            request.todo.append(request.next_id)
            request.next_id += 1

    def _check_leases(self, now: float) -> None:
        for worker in list(self._workers.values()):
            if not worker.outstanding:
                continue
            if now - worker.last_heard > self.options.lease_s:
                self._lose(
                    worker.worker_id, f"silent for {now - worker.last_heard:.1f} s", ban=True
                )
            elif now - worker.last_progress > self.options.stall_s:
                why = f"no episode for {now - worker.last_progress:.1f} s while holding work"
                self._lose(worker.worker_id, why, ban=True)

    def _lose(self, worker_id: str, why: str, *, ban: bool) -> None:
        """Give the worker's unfinished episodes to the others. A worker that went silent
        while holding work (stopped, hung) is banned: when it wakes, its work is stale."""
        worker = self._workers.pop(worker_id)
        self._lost[worker_id] = why
        self._stale.setdefault(worker_id, set()).update(worker.outstanding)
        for request_id, eid in worker.outstanding:
            request = self._requests.get(request_id)
            if request is not None and request.in_flight.get(eid) == worker_id:
                del request.in_flight[eid]
                bisect.insort(request.todo, eid)
        log.warning("worker %s lost (%s); %d unfinished episodes go to the others",
                    worker_id, why, len(worker.outstanding))  # fmt: skip
        if not ban:
            return
        self._banned.add(worker_id)
        proc = self._procs.get(worker_id)
        if proc is not None and proc.poll() is None:
            proc.kill()  # and the respawn check starts a fresh one in its place

    def _dispatch(self) -> None:
        for request in list(self._requests.values()):
            if request.kind == "train":
                self._issue(request)
            self._hand_out(request)

    def _hand_out(self, request: _Request) -> None:
        """Ids one at a time to the least-loaded live worker, so that a small round is
        spread over all of them; then one message per worker."""
        batches: dict[str, list[int]] = {}

        def held(w: _Worker) -> int:
            return w.load + len(batches.get(w.worker_id, ()))

        while request.todo:
            free = [w for w in self._workers.values() if w.live and held(w) < self.options.window]
            if not free:
                break
            worker = min(free, key=lambda w: (held(w), w.episodes))
            batches.setdefault(worker.worker_id, []).append(request.todo.pop(0))
        for worker_id, ids in batches.items():
            self._send(self._workers[worker_id], request, ids)

    def _send(self, worker: _Worker, request: _Request, ids: list[int]) -> None:
        import zenoh

        if not worker.outstanding:
            worker.last_progress = time.monotonic()  # its stall clock starts with its work
        send_policy = request.digest not in worker.digests
        supervised = request.kind == "train" or self.supervise_evaluation
        supervisor_digest = self.supervisor_digest if supervised else None
        send_supervisor = (
            supervisor_digest is not None and supervisor_digest not in worker.supervisors
        )
        message = Assign(
            sender=LEARNER,
            request_id=request.request_id,
            kind=request.kind,
            task=self.task_id,
            run_seed=self.run_seed,
            exploration=self.exploration,
            policy_version=request.policy.version,
            policy_digest=request.digest,
            episode_ids=ids,
            reset_seeds=[request.reset_seeds[i] for i in ids] if request.kind == "eval" else [],
            policy=request.policy if send_policy else None,
            lease_s=self.options.lease_s,
            supervisor_digest=supervisor_digest,
            supervisor=self.supervisor if send_supervisor else None,
        )
        key = self.keys.work(worker.worker_id)
        # BLOCK, not Zenoh's default of dropping under congestion: an assignment that
        # carries the weights must arrive, or the worker cannot run what follows it.
        self._session.put(
            key,
            encode(key, self.token.secret, self.token.job, message),
            congestion_control=zenoh.CongestionControl.BLOCK,
        )
        if send_policy:
            worker.digests.append(request.digest)
        if send_supervisor and supervisor_digest is not None:
            worker.supervisors.append(supervisor_digest)
        stale = self._stale.get(worker.worker_id, set())
        for eid in ids:
            request.in_flight[eid] = worker.worker_id
            worker.outstanding.add((request.request_id, eid))
            stale.discard((request.request_id, eid))  # given back to it: no longer stale
