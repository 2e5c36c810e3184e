"""A request of the learner as the dispatcher tracks it: a training round or an evaluation,
the ids it has issued, those in flight and with whom, the episodes that are here, and its
result once the ones it needs have all come.

A ``Round`` knows nothing of workers beyond their ids: who gets which id, and when a
worker is lost, is the dispatcher's to decide (``dispatch.py``).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from functools import cached_property

from agent.episode import Episode
from agent.policy import PolicySnapshot
from service.transport.checks import EpisodeDims, check_episode
from service.transport.messages import policy_digest
from service.transport.supervisor_spec import SupervisorSpec
from service.transport.wire import ProtocolError


@dataclass
class Round:
    """One request of the learner: a training round or an evaluation, and its progress."""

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
    supervisor: SupervisorSpec | None = None
    """Its episodes' supervisor where it is not the job's (an estimate learning online)."""
    unsupervised: bool = False  # an evaluation of the policy alone, whatever the job's supervisor

    @cached_property
    def supervisor_digest(self) -> str | None:
        return None if self.supervisor is None else self.supervisor.digest()

    def issue(self, mean_len: float) -> None:
        """New training ids, as many as the round still needs by the mean episode length."""
        length = max(1.0, mean_len)
        while (
            self.steps_received + length * (len(self.todo) + len(self.in_flight)) < self.min_steps
        ):
            self.todo.append(self.next_id)
            self.next_id += 1

    def check(self, episode: Episode, dims: EpisodeDims) -> None:
        """Raise ``ProtocolError``, with the reason it is counted under, if a new episode is
        not one of this round's to store: an id asked of no one, another policy's episode,
        or one the replay buffer cannot take."""
        eid = episode.episode_id
        if eid not in self.in_flight and eid not in self.todo:
            raise ProtocolError("unassigned", f"episode {eid} was not asked of anyone")
        if episode.policy_version != self.policy.version:
            raise ProtocolError("invalid", f"policy version {episode.policy_version}")
        check_episode(episode, dims)

    def episodes(self) -> list[Episode] | None:
        """The round's result once every episode it needs is here, else None."""
        if self.kind == "eval":
            if len(self.received) < len(self.reset_seeds):
                return None
            return [self.received[-1 - i] for i in range(len(self.reset_seeds))]
        # The shortest run of ids from the first that reaches min_steps: exactly the
        # episodes LocalCollector would return; any later ones are not needed.
        episodes, steps, eid = [], 0, self.first_id
        while steps < self.min_steps and eid in self.received:
            episodes.append(self.received[eid])
            steps += len(self.received[eid])
            eid += 1
        return episodes if steps >= self.min_steps else None


def training_round(request_id: int, policy: PolicySnapshot, first_id: int, min_steps: int) -> Round:
    """Episodes from ``first_id`` on until they hold ``min_steps`` steps."""
    return Round(
        request_id,
        "train",
        policy,
        policy_digest(policy),
        first_id=first_id,
        min_steps=min_steps,
        next_id=first_id,
    )


def evaluation_round(
    request_id: int, policy: PolicySnapshot, test_seeds: list[int], *, unsupervised: bool = False
) -> Round:
    """One episode per test seed, with ids -1, -2, ... so they never meet training ids;
    ``unsupervised``: without the supervisor, whatever the job's supervisor."""
    seeds = {-1 - i: seed for i, seed in enumerate(test_seeds)}
    return Round(
        request_id,
        "eval",
        policy,
        policy_digest(policy),
        reset_seeds=seeds,
        todo=sorted(seeds),
        unsupervised=unsupervised,
    )
