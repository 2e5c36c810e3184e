"""``ZenohLink``: the learner's Zenoh session for one job, and nothing else.

It opens the session, declares the subscriber for the workers' frames, the liveliness
subscriber for their tokens and the learner's own token, and queues what arrives as
events for the collector's dispatcher thread: ``("alive", key, present)`` and
``("sample", key, payload)``. It authenticates a frame before the dispatcher sees it (a
refused one is counted in ``rejects`` and dropped), and it sends what the dispatcher
decides: assignments to one worker (as the ``Assign`` messages ``JobTerms`` makes of
them), and the ``Stop`` that ends the job for all.
"""

from __future__ import annotations

import contextlib
import logging
import queue
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any

from agent.config import ConfigError
from service.transport.checks import RejectLog
from service.transport.keys import JobKeys, JobToken, zenoh_config
from service.transport.messages import Assign, Message, Stop
from service.transport.supervisor_spec import SupervisorSpec
from service.transport.wire import ProtocolError, decode, encode

if TYPE_CHECKING:
    from service.transport.decisions import Assignment

log = logging.getLogger("shepherd.collector")
LEARNER = "learner"
"""The sender name of every message the learner publishes."""


@dataclass(frozen=True)
class JobTerms:
    """What every assignment of the job says besides its round and ids."""

    task: str
    run_seed: int
    exploration: dict[str, float]
    lease_s: float
    supervisor: SupervisorSpec | None = None

    def assign(self, d: Assignment) -> Assign:
        """The message that carries out the dispatcher's assignment ``d``."""
        round_ = d.round
        evaluation = round_.kind == "eval"
        return Assign(
            sender=LEARNER,
            request_id=round_.request_id,
            kind=round_.kind,
            task=self.task,
            run_seed=self.run_seed,
            exploration=self.exploration,
            policy_version=round_.policy.version,
            policy_digest=round_.digest,
            episode_ids=list(d.episode_ids),
            reset_seeds=[round_.reset_seeds[i] for i in d.episode_ids] if evaluation else [],
            policy=round_.policy if d.with_policy else None,
            lease_s=self.lease_s,
            supervisor_digest=d.supervisor_digest,
            supervisor=(round_.supervisor or self.supervisor) if d.with_supervisor else None,
        )


class ZenohLink:
    """The session, its declarations, the queue of what arrived, and the sends."""

    def __init__(
        self, token: JobToken, terms: JobTerms, listen: list[str], connect: list[str]
    ) -> None:
        import zenoh

        self.token = token
        self.terms = terms
        self.keys = JobKeys(token.job)
        self.rejects = RejectLog(log)
        self.events: queue.Queue[tuple[Any, ...]] = queue.Queue()
        self._declared: list[Any] = []
        try:
            self.session = zenoh.open(
                zenoh_config("peer", listen=listen, connect=connect, lease_s=terms.lease_s)
            )
        except zenoh.ZError as exc:  # a port in use, an address not of this machine
            where = ", ".join(listen + connect)
            raise ConfigError(f"cannot open the workers' Zenoh session on {where}: {exc}") from None

    def declare(self) -> None:
        """Start hearing the workers, and show them the learner is here."""
        liveliness = self.session.liveliness()
        self._declared = [
            self.session.declare_subscriber(self.keys.from_all, self._on_sample),
            liveliness.declare_subscriber(self.keys.alive_all, self._on_alive, history=True),
            liveliness.declare_token(self.keys.learner),
        ]

    def next_events(self, timeout_s: float, most: int = 256) -> list[tuple[Any, ...]]:
        """What arrived: waits up to ``timeout_s`` for the first, takes the rest there are."""
        try:
            events = [self.events.get(timeout=timeout_s)]
        except queue.Empty:
            return []
        while len(events) < most:
            try:
                events.append(self.events.get_nowait())
            except queue.Empty:
                break
        return events

    def open_frame(self, key: str, data: bytes) -> tuple[str, Message] | None:
        """The sending worker and its message, or None for a frame refused here: not on a
        worker's key, not authentic, or sent in another's name."""
        worker_id = self.keys.worker_of(key, "from")
        if worker_id is None:
            self.rejects.reject("malformed", key, "not a worker's key")
            return None
        try:
            message = decode(key, self.token.secret, self.token.job, data)
        except ProtocolError as exc:
            self.rejects.reject(exc.reason, key, exc.detail)
            return None
        if message.sender != worker_id:
            self.rejects.reject("invalid", key, f"sender {message.sender!r} on another's key")
            return None
        return worker_id, message

    def token_owner(self, key: str) -> str | None:
        """The worker whose liveliness token ``key`` is, or None for any other key."""
        return self.keys.worker_of(key, "worker")

    def send(self, d: Assignment) -> None:
        """Publish assignment ``d`` to its worker."""
        import zenoh

        key = self.keys.work(d.worker_id)
        message = self.terms.assign(d)
        # BLOCK, not Zenoh's default of dropping under congestion: an assignment that
        # carries the weights must arrive, or the worker cannot run what follows it.
        self.session.put(
            key,
            encode(key, self.token.secret, self.token.job, message),
            congestion_control=zenoh.CongestionControl.BLOCK,
        )

    def send_stop(self) -> None:
        """End the job for every worker; a failure here is not the learner's to raise."""
        with contextlib.suppress(Exception):
            self.session.put(
                self.keys.control,
                encode(self.keys.control, self.token.secret, self.token.job, Stop(LEARNER)),
            )

    def close(self) -> None:
        with contextlib.suppress(Exception):
            self.session.close()

    def _on_sample(self, sample: Any) -> None:
        self.events.put(("sample", str(sample.key_expr), sample.payload.to_bytes()))

    def _on_alive(self, sample: Any) -> None:
        import zenoh

        self.events.put(("alive", str(sample.key_expr), sample.kind == zenoh.SampleKind.PUT))
