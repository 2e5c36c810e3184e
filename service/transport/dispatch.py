"""The collector's rules as a state machine: events and a clock in, decisions out.

``Dispatcher`` decides which worker runs which episode ids, and nothing else: it holds no
thread, socket, process or clock. Its caller (``ZenohCollector``) feeds it what happened
(a worker's token came or went, a frame arrived from it, its process exited, a round was
asked for, time passed) with the time ``now`` from its own clock, and carries out the
decisions it returns: the assignments to send, the workers lost (and whether to kill
them), the frames to refuse, the rounds finished. So the same events give the same
decisions, and the rules below can be tested with hand-built events and times. What it
tracks of each request is a ``Round`` (``rounds.py``); what it returns are the records
of ``decisions.py``.

The rules: each live worker holds at most ``window`` ids at once, and ids go one at a time
to the least-loaded worker (so a fast worker takes more, and a small round is spread over
all of them); a training round asks for as many ids as it still needs by the mean episode
length; a worker that holds work and is silent for ``lease_s``, or heartbeats but returns
no episode for ``stall_s``, is lost and banned (never trusted again); a worker whose token
goes is lost, not banned; a lost worker's unfinished ids go back to the others, and the
episodes it later returns for them are stale; an episode is stored once, by id, and a
round ends with exactly the episodes ``LocalCollector`` would return.
"""

from __future__ import annotations

import bisect
from collections import Counter, deque
from collections.abc import Iterable
from dataclasses import dataclass, field

from service.transport.checks import EpisodeDims
from service.transport.decisions import (
    Assignment,
    Decision,
    Rejected,
    RoundFinished,
    WorkerLost,
    WorkerReturned,
)
from service.transport.messages import (
    POLICY_CACHE_SIZE,
    SUPERVISOR_CACHE_SIZE,
    EpisodeResult,
    Failure,
    Heartbeat,
    Message,
)
from service.transport.rounds import Round
from service.transport.wire import ProtocolError
from service.transport.worker_status import WorkerSummary


@dataclass
class WorkerState:
    """What the dispatcher knows of one worker."""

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


def overdue(
    workers: Iterable[WorkerState], rules: DispatchRules, now: float
) -> list[tuple[str, str]]:
    """The workers holding work that are silent past their lease, or that heartbeat but
    returned no episode for ``stall_s`` (alive, yet of no use), each with why."""
    out = []
    for worker in workers:
        if not worker.outstanding:
            continue
        if now - worker.last_heard > rules.lease_s:
            out.append((worker.worker_id, f"silent for {now - worker.last_heard:.1f} s"))
        elif now - worker.last_progress > rules.stall_s:
            why = f"no episode for {now - worker.last_progress:.1f} s while holding work"
            out.append((worker.worker_id, why))
    return out


def share_out(todo: list[int], workers: Iterable[WorkerState], window: int) -> dict[str, list[int]]:
    """Take ids from the head of ``todo`` one at a time, each to the least-loaded live
    worker with room in its ``window`` (the one with fewer episodes on a tie), so that a
    small round is spread over all of them and a fast worker, which frees its window
    sooner, takes more."""
    live = [w for w in workers if w.live]
    batches: dict[str, list[int]] = {}

    def held(w: WorkerState) -> int:
        return w.load + len(batches.get(w.worker_id, ()))

    while todo:
        free = [w for w in live if held(w) < window]
        if not free:
            break
        worker = min(free, key=lambda w: (held(w), w.episodes))
        batches.setdefault(worker.worker_id, []).append(todo.pop(0))
    return batches


@dataclass(frozen=True)
class DispatchRules:
    """The numbers the dispatcher's rules run by (see ``WorkerOptions``)."""

    lease_s: float = 5.0
    stall_s: float = 120.0
    window: int = 2


class Dispatcher:
    """Every scheduling decision of the collector; see the module docstring."""

    def __init__(
        self,
        rules: DispatchRules,
        dims: EpisodeDims,
        *,
        supervisor_digest: str | None = None,
        supervise_evaluation: bool = True,
        episode_steps_hint: int | None = None,
    ) -> None:
        self.rules = rules
        self.dims = dims
        self.supervisor_digest = supervisor_digest
        self.supervise_evaluation = supervise_evaluation
        self.mean_len = float(episode_steps_hint or 50)
        self._len_count = 0
        self.workers: dict[str, WorkerState] = {}
        self.rounds: dict[int, Round] = {}
        self.lost: dict[str, str] = {}
        """Every worker lost so far, with why."""
        self.banned: set[str] = set()
        """Workers lost by silence or exit: never trusted again, whatever they send."""
        self.stale: dict[str, set[tuple[int, int]]] = {}
        """The unfinished work of workers that left, refused if they come back with it."""
        self.episodes_by_worker: Counter[str] = Counter()
        self.discarded: Counter[str] = Counter()

    # -- events ----------------------------------------------------------------------------

    def add_round(self, round_: Round) -> list[Decision]:
        self.rounds[round_.request_id] = round_
        return self._maybe_finish(round_)  # a round of 0 steps needs no episode

    def token(self, worker_id: str, present: bool) -> list[Decision]:
        """A worker's liveliness token came (``present``) or went."""
        if worker_id in self.banned:
            return [WorkerReturned(worker_id, trusted=False)] if present else []
        if not present:
            if worker_id in self.workers:
                return [self._lose(worker_id, "its liveliness token went away", ban=False)]
            return []
        out: list[Decision] = []
        if worker_id in self.lost and worker_id not in self.workers:
            # A router restart or a network cut takes tokens away without any fault of
            # the worker's: it gets new work, and its old work stays with the others.
            out.append(WorkerReturned(worker_id, trusted=True))
        self.workers.setdefault(worker_id, WorkerState(worker_id)).token_seen = True
        return out

    def frame(self, key: str, worker_id: str, message: Message, now: float) -> list[Decision]:
        """An authenticated message from ``worker_id`` on ``key``."""
        if worker_id in self.banned:
            return [Rejected("lost", key, f"worker {worker_id} went silent; it is not trusted")]
        if isinstance(message, Heartbeat):
            beating = self.workers.setdefault(worker_id, WorkerState(worker_id))
            beating.authenticated = True
            beating.last_heard = now
            return []
        if isinstance(message, EpisodeResult):
            worker = self.workers.get(worker_id)
            if worker is None or not worker.live:
                return [Rejected("unassigned", key, f"an episode from unknown {worker_id}")]
            worker.last_heard = worker.last_progress = now
            if (message.request_id, message.episode.episode_id) in self.stale.get(worker_id, ()):
                return [Rejected("stale", key, "work given to others when this worker left")]
            return self._accept(key, worker, message)
        if isinstance(message, Failure) and worker_id in self.workers:
            return self._fail(message)
        return [Rejected("invalid", key, f"a {type(message).__name__} from a worker")]

    def process_exited(self, worker_id: str, code: int | None) -> list[Decision]:
        """A local worker's process ended: lost at once, without waiting for its lease."""
        if worker_id not in self.workers:
            return []
        return [self._lose(worker_id, f"process exited with code {code}", ban=True)]

    def tick(self, now: float) -> list[Decision]:
        """Time passed: lose the silent and the stalled, then hand out the work there is."""
        out: list[Decision] = [
            self._lose(worker_id, why, ban=True)
            for worker_id, why in overdue(self.workers.values(), self.rules, now)
        ]
        for round_ in list(self.rounds.values()):
            if round_.kind == "train":
                round_.issue(self.mean_len)
            out += self._hand_out(round_, now)
        return out

    # -- what it knows ---------------------------------------------------------------------

    def live_workers(self) -> list[str]:
        return sorted(w.worker_id for w in self.workers.values() if w.live)

    def summary(self, rejected: dict[str, int]) -> WorkerSummary:
        return WorkerSummary(
            live_workers=self.live_workers(),
            lost_workers=dict(self.lost),
            untrusted_workers=sorted(self.banned),
            episodes_by_worker=dict(self.episodes_by_worker),
            rejected=rejected,
            discarded=dict(self.discarded),
        )

    # -- the rules -------------------------------------------------------------------------

    def _accept(self, key: str, worker: WorkerState, message: EpisodeResult) -> list[Decision]:
        episode = message.episode
        round_ = self.rounds.get(message.request_id)
        eid = episode.episode_id
        if round_ is None:
            self.discarded["after its request ended"] += 1
            worker.outstanding.discard((message.request_id, eid))
            return []
        if eid in round_.received:
            self.discarded["duplicate"] += 1
            return []
        try:
            round_.check(episode, self.dims)
        except ProtocolError as exc:
            return [Rejected(exc.reason, key, exc.detail)]
        holder = round_.in_flight.pop(eid, None)
        if holder is None:
            round_.todo.remove(eid)
        elif holder in self.workers:
            self.workers[holder].outstanding.discard((round_.request_id, eid))
        round_.received[eid] = episode
        round_.steps_received += len(episode)
        worker.episodes += 1
        self.episodes_by_worker[worker.worker_id] += 1
        if round_.kind == "train":
            self._len_count += 1
            self.mean_len += (len(episode) - self.mean_len) / self._len_count
        return self._maybe_finish(round_)

    def _maybe_finish(self, round_: Round) -> list[Decision]:
        episodes = round_.episodes()
        if episodes is None:
            return []
        self._end(round_)
        return [RoundFinished(round_.request_id, episodes=episodes)]

    def _fail(self, failure: Failure) -> list[Decision]:
        round_ = self.rounds.get(failure.request_id)
        if round_ is None:
            return []
        self._end(round_)
        error = f"worker {failure.sender} could not run its episodes: {failure.detail}"
        return [RoundFinished(round_.request_id, error=error)]

    def _end(self, round_: Round) -> None:
        for eid, holder in round_.in_flight.items():
            if holder in self.workers:
                self.workers[holder].outstanding.discard((round_.request_id, eid))
        del self.rounds[round_.request_id]

    def _lose(self, worker_id: str, why: str, *, ban: bool) -> WorkerLost:
        """Give the worker's unfinished episodes to the others. A worker that went silent
        while holding work (stopped, hung) is banned: when it wakes, its work is stale."""
        worker = self.workers.pop(worker_id)
        self.lost[worker_id] = why
        self.stale.setdefault(worker_id, set()).update(worker.outstanding)
        for request_id, eid in worker.outstanding:
            round_ = self.rounds.get(request_id)
            if round_ is not None and round_.in_flight.get(eid) == worker_id:
                del round_.in_flight[eid]
                bisect.insort(round_.todo, eid)
        if ban:
            self.banned.add(worker_id)
        return WorkerLost(worker_id, why, banned=ban, unfinished=len(worker.outstanding))

    def _hand_out(self, round_: Round, now: float) -> list[Decision]:
        batches = share_out(round_.todo, self.workers.values(), self.rules.window)
        return [self._assign(self.workers[wid], round_, ids, now) for wid, ids in batches.items()]

    def _assign(self, worker: WorkerState, round_: Round, ids: list[int], now: float) -> Assignment:
        if not worker.outstanding:
            worker.last_progress = now  # its stall clock starts with its work
        with_policy = round_.digest not in worker.digests
        supervised = round_.kind == "train" or (
            self.supervise_evaluation and not round_.unsupervised
        )
        own = round_.supervisor_digest or self.supervisor_digest
        supervisor_digest = own if supervised else None
        with_supervisor = (
            supervisor_digest is not None and supervisor_digest not in worker.supervisors
        )
        if with_policy:
            worker.digests.append(round_.digest)
        if with_supervisor and supervisor_digest is not None:
            worker.supervisors.append(supervisor_digest)
        stale = self.stale.get(worker.worker_id, set())
        for eid in ids:
            round_.in_flight[eid] = worker.worker_id
            worker.outstanding.add((round_.request_id, eid))
            stale.discard((round_.request_id, eid))  # given back to it: no longer stale
        return Assignment(
            worker.worker_id,
            round_.request_id,
            tuple(ids),
            with_policy,
            supervisor_digest,
            with_supervisor,
            round_,
        )
