"""Region-of-attraction estimates, seen by the supervisor as one verb: ``margin``.

An estimate answers, for a batch of (observation, goal), how far inside the guide's
estimated region of attraction (RoA) each state lies: 1 at its centre, 0 on its
boundary, negative outside. The takeover rule needs nothing else, so model-based and
data-driven estimates are interchangeable.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any, Protocol

import numpy as np


class RoAEstimate(Protocol):
    def margin(self, obs: np.ndarray, goal: np.ndarray) -> np.ndarray:
        """Batched: ``obs [B, o]``, ``goal [B, g]`` to margins ``[B]``."""
        ...


@dataclass(frozen=True)
class LevelSetEstimate:
    """The sublevel set ``{e : e' P e <= level}`` of a quadratic Lyapunov function.

    ``e`` is the error from the state the goal asks for: ``obs - goal @ goal_to_state``,
    with the dimensions in ``wrap_dims`` (angles) wrapped to ``[-pi, pi)``. The margin is
    ``1 - V(e) / level``.
    """

    p: np.ndarray
    """``[n, n]``, symmetric positive definite."""
    level: float
    goal_to_state: np.ndarray
    """``[goal_dim, n]``: the state a goal asks for is ``goal @ goal_to_state``."""
    wrap_dims: tuple[int, ...] = ()

    def __post_init__(self) -> None:
        if not self.level > 0:
            raise ValueError(f"level set needs a positive level, got {self.level}")

    def error(self, obs: np.ndarray, goal: np.ndarray) -> np.ndarray:
        e = np.asarray(obs, np.float64) - np.asarray(goal, np.float64) @ self.goal_to_state
        for d in self.wrap_dims:
            e[:, d] = (e[:, d] + np.pi) % (2 * np.pi) - np.pi
        return e

    def value(self, error: np.ndarray) -> np.ndarray:
        """``V(e) = e' P e``, batched over the leading dimensions."""
        return np.einsum("...i,ij,...j->...", error, self.p, error)

    def margin(self, obs: np.ndarray, goal: np.ndarray) -> np.ndarray:
        return 1.0 - self.value(self.error(obs, goal)) / self.level

    def to_json(self) -> dict[str, Any]:
        return {
            "p": self.p.tolist(),
            "level": self.level,
            "goal_to_state": self.goal_to_state.tolist(),
            "wrap_dims": list(self.wrap_dims),
        }

    @classmethod
    def from_json(cls, data: dict[str, Any]) -> LevelSetEstimate:
        return cls(
            p=np.asarray(data["p"], np.float64),
            level=float(data["level"]),
            goal_to_state=np.asarray(data["goal_to_state"], np.float64),
            wrap_dims=tuple(int(d) for d in data["wrap_dims"]),
        )


@dataclass(frozen=True)
class Measured:
    """An estimate against labelled states: which of them the guide recovered."""

    states: int
    inside: float
    """Share of the states inside the estimate (margin >= 0)."""
    precision: float
    """Share of the states inside that the guide recovered (0 when none is inside)."""
    coverage: float
    """Share of the recovered states inside (1 - the estimate's conservatism; 0 when none
    recovered)."""
    recovered: float
    """Share of the states the guide recovered."""


def measure(margins: np.ndarray, recovered: np.ndarray) -> Measured:
    inside = np.asarray(margins) >= 0.0
    rec = np.asarray(recovered, bool)
    return Measured(
        states=len(rec),
        inside=float(inside.mean()),
        precision=float((rec & inside).sum() / max(1, inside.sum())),
        coverage=float((rec & inside).sum() / max(1, rec.sum())),
        recovered=float(rec.mean()),
    )
