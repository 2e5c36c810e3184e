"""What the dispatcher decides, as records for its caller (``ZenohCollector``) to carry
out: an assignment to send, a worker lost (and whether to kill it) or back, a frame to
refuse, a round finished. Each event of ``Dispatcher`` returns a list of them."""

from __future__ import annotations

from dataclasses import dataclass, field

from agent.episode import Episode
from service.transport.rounds import Round


@dataclass(frozen=True)
class Assignment:
    """Send ``episode_ids`` of a round to a worker, with the weights and the supervisor
    only where the worker does not hold them yet."""

    worker_id: str
    request_id: int
    episode_ids: tuple[int, ...]
    with_policy: bool
    supervisor_digest: str | None
    with_supervisor: bool
    round: Round = field(compare=False, repr=False)


@dataclass(frozen=True)
class WorkerLost:
    """A worker is lost; its ``unfinished`` episodes went to the others. A ``banned`` one
    is never trusted again, and its local process, if any, is to be killed."""

    worker_id: str
    why: str
    banned: bool
    unfinished: int


@dataclass(frozen=True)
class WorkerReturned:
    """A lost worker's token is back: it gets new work if ``trusted``, else none."""

    worker_id: str
    trusted: bool


@dataclass(frozen=True)
class Rejected:
    """A frame refused, to be counted and logged."""

    reason: str
    key: str
    detail: str


@dataclass(frozen=True)
class RoundFinished:
    """A round ended: with its ``episodes``, or with an ``error`` a worker reported."""

    request_id: int
    episodes: list[Episode] | None = None
    error: str | None = None


Decision = Assignment | WorkerLost | WorkerReturned | Rejected | RoundFinished
