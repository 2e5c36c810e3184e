"""The data-driven estimate, for tasks without a model: the guide's value above a threshold.

``V^G(s, g) = Q^G(s, a_G(s, g), g)`` is the discounted return the guide expects from
``s``; with rewards in {-1, 0} it runs from ``-1/(1-gamma)`` (never reaches the goal) to
0 (there already). The estimate is ``{V^G >= threshold}``, with the threshold calibrated
on measured guide rollouts from perturbed states: the lowest value above which the guide
recovered at least ``precision`` of the states (see ``calibrate_threshold``). Its margin
is ``(V^G - threshold) / (top - threshold)``: 1 at the top, 0 on the threshold.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any, Protocol

import numpy as np

from controllers.protocols import Actor


class GuideValue(Protocol):
    def q(self, obs: np.ndarray, goal: np.ndarray, action: np.ndarray) -> Any:
        """``Q^G(s, a)``, batched: ``[B]`` (array-like)."""
        ...


@dataclass(frozen=True)
class ValueEstimate:
    value: GuideValue
    guide: Actor
    threshold: float
    top: float = 0.0
    """The largest value the task's returns allow (0 for sparse rewards in {-1, 0})."""

    def __post_init__(self) -> None:
        if not self.threshold < self.top:
            raise ValueError(f"value threshold {self.threshold} must be below {self.top}")

    def values(self, obs: np.ndarray, goal: np.ndarray) -> np.ndarray:
        action = np.asarray(self.guide.act(obs, goal), np.float32)
        q = self.value.q(np.asarray(obs, np.float32), np.asarray(goal, np.float32), action)
        return np.asarray(q, np.float64).reshape(len(obs))

    def margin(self, obs: np.ndarray, goal: np.ndarray) -> np.ndarray:
        return (self.values(obs, goal) - self.threshold) / (self.top - self.threshold)

    def margin_after(self, obs: np.ndarray, goal: np.ndarray, action: np.ndarray) -> np.ndarray:
        """The margin of doing ``action`` and then following the guide: ``Q^G(s, a)``
        against the same threshold (``V^G(s)`` is ``Q^G`` at the guide's own action)."""
        f32 = np.float32
        q = self.value.q(np.asarray(obs, f32), np.asarray(goal, f32), np.asarray(action, f32))
        values = np.asarray(q, np.float64).reshape(len(obs))
        return (values - self.threshold) / (self.top - self.threshold)


@dataclass(frozen=True)
class Calibration:
    threshold: float
    precision: float
    """Share of the calibration states at or above the threshold that the guide recovered."""
    inside: float
    """Share of all calibration states at or above the threshold."""
    recovered: float
    """Share of all calibration states that the guide recovered."""
    missed: float
    """Share of the recovered states below the threshold (the estimate's conservatism)."""


def calibrate_threshold(
    values: np.ndarray, recovered: np.ndarray, precision: float = 0.9, min_inside: int = 5
) -> Calibration:
    """The lowest threshold ``t`` (one of ``values``) such that of the states with
    ``V >= t`` the guide recovered at least ``precision``, and at least ``min_inside``
    of them lie there. Raises ValueError when no threshold qualifies."""
    values = np.asarray(values, np.float64)
    recovered = np.asarray(recovered, bool)
    order = np.argsort(-values, kind="stable")
    hits = np.cumsum(recovered[order])
    counts = np.arange(1, len(values) + 1)
    ok = (hits / counts >= precision) & (counts >= min_inside)
    # Equal values must fall on the same side of the threshold: only the last of a run
    # of equal values is a valid cut.
    sorted_values = values[order]
    last_of_tie = np.append(sorted_values[1:] != sorted_values[:-1], True)
    ok &= last_of_tie
    if not ok.any():
        raise ValueError(
            f"no value threshold has {precision:.0%} of the guide's rollouts above it "
            f"recovering ({recovered.mean():.0%} recover overall)"
        )
    k = int(np.flatnonzero(ok)[-1])
    threshold = float(sorted_values[k])
    inside = values >= threshold
    n_rec = max(1, int(recovered.sum()))
    return Calibration(
        threshold=threshold,
        precision=float(recovered[inside].mean()),
        inside=float(inside.mean()),
        recovered=float(recovered.mean()),
        missed=float((recovered & ~inside).sum() / n_rec),
    )
