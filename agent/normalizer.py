"""Running mean/std normalisation with clipping, as in the HER baselines."""

from __future__ import annotations

import numpy as np


class Normalizer:
    """Tracks the mean and std of a vector quantity over everything it has seen.

    Sums are kept in float64 so that the statistics of a million samples do not drift;
    the std has a floor ``eps`` so that a constant feature (a goal coordinate that never
    changes) is not blown up, and normalised values are clipped to ``[-clip, clip]``.
    """

    def __init__(self, size: int, eps: float = 0.01, clip: float = 5.0) -> None:
        self.size = size
        self.eps = eps
        self.clip = clip
        self.sum = np.zeros(size, np.float64)
        self.sumsq = np.zeros(size, np.float64)
        self.count = 0
        self.mean = np.zeros(size, np.float32)
        self.std = np.ones(size, np.float32)

    def update(self, x: np.ndarray) -> None:
        if self.size == 0:  # tasks without goals have an empty goal vector
            return
        x = np.asarray(x, np.float64).reshape(-1, self.size)
        if len(x) == 0:
            return
        self.sum += x.sum(axis=0)
        self.sumsq += np.square(x).sum(axis=0)
        self.count += len(x)
        self._refresh()

    def _refresh(self) -> None:
        mean = self.sum / self.count
        var = np.maximum(self.eps**2, self.sumsq / self.count - np.square(mean))
        self.mean = mean.astype(np.float32)
        self.std = np.sqrt(var).astype(np.float32)

    def normalize(self, x: np.ndarray) -> np.ndarray:
        return np.clip((x - self.mean) / self.std, -self.clip, self.clip).astype(np.float32)

    def state_dict(self) -> dict[str, np.ndarray | int]:
        return {"sum": self.sum.copy(), "sumsq": self.sumsq.copy(), "count": self.count}

    def load_state_dict(self, state: dict) -> None:
        self.sum = np.array(state["sum"], np.float64)
        self.sumsq = np.array(state["sumsq"], np.float64)
        self.count = int(state["count"])
        if self.count:
            self._refresh()
