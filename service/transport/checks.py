"""What the learner checks of what workers send, beyond the frame: episodes the replay buffer
can take, and a count of everything refused."""

from __future__ import annotations

import logging
import threading
from collections import Counter
from dataclasses import dataclass

import numpy as np

from agent.episode import NAME_SEP, Episode
from service.transport.wire import ProtocolError


@dataclass(frozen=True)
class EpisodeDims:
    """The sizes a task's episodes must have."""

    obs_dim: int
    goal_dim: int
    act_dim: int


def check_episode(episode: Episode, dims: EpisodeDims) -> None:
    """Refuse an episode the replay buffer could not take: wrong shapes, non-finite values."""
    t = len(episode.actions)
    expected = {
        "obs": (t + 1, dims.obs_dim),
        "achieved_goal": (t + 1, dims.goal_dim),
        "desired_goal": (t, dims.goal_dim),
        "actions": (t, dims.act_dim),
        "rewards": (t,),
    }
    if t < 1:
        raise ProtocolError("invalid", "an episode with no steps")
    for name, shape in expected.items():
        array = getattr(episode, name)
        if array.shape != shape:
            raise ProtocolError("invalid", f"episode {name} has shape {array.shape}, not {shape}")
        if array.dtype.kind != "f" or not np.isfinite(array).all():
            raise ProtocolError("invalid", f"episode {name} is not finite floats")
    names = episode.unsafe_names.split(NAME_SEP) if episode.unsafe_names else []
    by = episode.unsafe_by
    if by.shape != (t, len(names)) or by.dtype != np.bool_:
        raise ProtocolError(
            "invalid", f"episode unsafe_by is {by.dtype} {by.shape}, not bool {(t, len(names))}"
        )


class RejectLog:
    """Counts refused frames by reason and logs the first few of each, then every 100th,
    so that a flood of bad frames neither goes unseen nor fills the log."""

    def __init__(self, logger: logging.Logger, first: int = 5) -> None:
        self.counts: Counter[str] = Counter()
        self._logger = logger
        self._first = first
        self._lock = threading.Lock()

    def reject(self, reason: str, key: str, detail: str) -> None:
        with self._lock:
            self.counts[reason] += 1
            n = self.counts[reason]
        if n <= self._first or n % 100 == 0:
            self._logger.warning("rejected frame #%d (%s) on %s: %s", n, reason, key, detail)

    def snapshot(self) -> dict[str, int]:
        with self._lock:
            return dict(self.counts)

    @property
    def total(self) -> int:
        with self._lock:
            return sum(self.counts.values())
