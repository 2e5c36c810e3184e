"""The actor as plain arrays: what collection runs, and what workers receive.

The episode loop acts one step at a time; a 400-300 MLP in numpy costs a few tens of
microseconds per step and never competes with training for torch's threads. The same
snapshot, with a version, is what the learner publishes to simulator workers.
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import cached_property
from typing import Protocol

import numpy as np


class VersionedActor(Protocol):
    """What an evaluation runs: an actor (``controllers.protocols.Actor``'s ``act``) and the
    learner's policy version it holds, which its episodes record. A ``PolicySnapshot``, or
    an exported ONNX policy under onnxruntime (``agent.onnx_policy.OnnxPolicy``)."""

    @property
    def version(self) -> int: ...

    def act(self, obs: np.ndarray, goal: np.ndarray) -> np.ndarray: ...


@dataclass(frozen=True)
class PolicySnapshot:
    """Weights of the actor MLP and the normaliser statistics it was trained with."""

    version: int
    weights: tuple[np.ndarray, ...]
    """``(W0, b0, W1, b1, ...)``, each ``W`` shaped ``[in, out]``."""
    obs_mean: np.ndarray
    obs_std: np.ndarray
    goal_mean: np.ndarray
    goal_std: np.ndarray
    clip: float

    def to_arrays(self) -> dict[str, np.ndarray]:
        """Flat named arrays: for checkpoints and for the wire."""
        arrays = {f"w{i}": w for i, w in enumerate(self.weights)}
        arrays.update(
            obs_mean=self.obs_mean,
            obs_std=self.obs_std,
            goal_mean=self.goal_mean,
            goal_std=self.goal_std,
            version=np.array(self.version),
            clip=np.array(self.clip),
        )
        return arrays

    @classmethod
    def from_arrays(cls, arrays: dict[str, np.ndarray]) -> PolicySnapshot:
        count = sum(1 for k in arrays if k.startswith("w"))
        return cls(
            version=int(arrays["version"]),
            weights=tuple(np.asarray(arrays[f"w{i}"], np.float32) for i in range(count)),
            obs_mean=np.asarray(arrays["obs_mean"], np.float32),
            obs_std=np.asarray(arrays["obs_std"], np.float32),
            goal_mean=np.asarray(arrays["goal_mean"], np.float32),
            goal_std=np.asarray(arrays["goal_std"], np.float32),
            clip=float(arrays["clip"]),
        )

    @cached_property
    def _input_stats(self) -> tuple[np.ndarray, np.ndarray]:
        """The normalisers of observation and goal side by side, for the concatenated input."""
        mean = np.concatenate([self.obs_mean, self.goal_mean]).astype(np.float32)
        std = np.concatenate([self.obs_std, self.goal_std]).astype(np.float32)
        return mean, std

    def act(self, obs: np.ndarray, goal: np.ndarray) -> np.ndarray:
        if obs.dtype == goal.dtype == self.obs_mean.dtype == self.goal_mean.dtype == np.float32:
            # The episode loop's case, a step at a time: the same float32 operations on
            # the values side by side, in one pass instead of two (a quarter of its time).
            mean, std = self._input_stats
            h = np.concatenate([obs, goal], axis=-1)
            h -= mean
            h /= std
            np.maximum(h, -self.clip, out=h)  # np.clip's own definition, without its wrapper
            np.minimum(h, self.clip, out=h)
        else:
            obs_n = np.clip((obs - self.obs_mean) / self.obs_std, -self.clip, self.clip)
            goal_n = np.clip((goal - self.goal_mean) / self.goal_std, -self.clip, self.clip)
            h = np.concatenate([obs_n, goal_n], axis=-1, dtype=np.float32)
        layers = len(self.weights) // 2
        for i in range(layers):
            h = h @ self.weights[2 * i] + self.weights[2 * i + 1]
            if i < layers - 1:
                np.maximum(h, 0.0, out=h)
        return np.tanh(h)
