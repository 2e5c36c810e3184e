"""The messages between the learner and its simulator workers, and what workers keep of them."""

from __future__ import annotations

import hashlib
from dataclasses import dataclass

import numpy as np

from agent.episode import Episode
from agent.policy import PolicySnapshot
from service.transport.supervisor_spec import SupervisorSpec

POLICY_CACHE_SIZE = 4
"""Policies a worker keeps by digest; the learner resends one a worker may have dropped."""
SUPERVISOR_CACHE_SIZE = 2
"""Supervisors a worker keeps built, by digest (a job has one)."""

LEARNER_GRACE_LEASES = 4
"""Leases a worker waits for a learner whose liveliness token went away (killed, or its
``Stop`` lost) before it ends: long enough for a restarted router to bring the token back."""


@dataclass(frozen=True)
class Assign:
    """Learner -> worker: run these episodes of request ``request_id`` with this policy.

    Training episodes (``kind == "train"``) are seeded by ``(run_seed, episode_id)``;
    evaluation episodes run noiselessly from ``reset_seeds``, one per episode id. The
    policy's weights travel with the first assignment that uses them (``policy`` is None
    when the worker already holds ``policy_digest``)."""

    sender: str
    request_id: int
    kind: str
    task: str
    run_seed: int
    exploration: dict[str, float]
    policy_version: int
    policy_digest: str
    episode_ids: list[int]
    reset_seeds: list[int]
    policy: PolicySnapshot | None = None
    lease_s: float = 5.0
    """The learner's lease: the worker heartbeats at least every quarter of it."""
    supervisor_digest: str | None = None
    """The supervisor to run every episode under; None: unsupervised."""
    supervisor: SupervisorSpec | None = None
    """The spec of ``supervisor_digest``, with the first assignment that uses it (as the
    policy travels)."""


@dataclass(frozen=True)
class EpisodeResult:
    """Worker -> learner: one whole episode of request ``request_id``."""

    sender: str
    request_id: int
    episode: Episode


@dataclass(frozen=True)
class Heartbeat:
    """Worker -> learner, every quarter lease: alive, authenticated, and how busy."""

    sender: str
    episodes_done: int


@dataclass(frozen=True)
class Stop:
    """Learner -> workers: the job is over."""

    sender: str


@dataclass(frozen=True)
class Failure:
    """Worker -> learner: this worker cannot run request ``request_id`` (a task it cannot
    build, say); the learner fails the request with ``detail`` rather than wait."""

    sender: str
    request_id: int
    detail: str


Message = Assign | EpisodeResult | Heartbeat | Stop | Failure


def policy_digest(policy: PolicySnapshot) -> str:
    """A content hash: the version stays 0 until the first update while the normaliser
    statistics already change, so a worker caches snapshots by digest, not by version."""
    h = hashlib.sha256()
    for name, array in sorted(policy.to_arrays().items()):
        a = np.asarray(array)  # tobytes() is C order; ascontiguousarray would make 0-d arrays 1-d
        h.update(f"{name}:{a.dtype.str}:{a.shape}".encode())
        h.update(a.tobytes())
    return h.hexdigest()[:32]
