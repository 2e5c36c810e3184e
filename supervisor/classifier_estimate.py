"""The classifier estimate, for tasks without a model: ``P(guide recovers | s, g)`` above a
threshold.

A small MLP with a logistic output, on (observation, goal) standardised by the statistics
of the states it was fitted on, fitted with binary cross-entropy to guide rollouts from
perturbed states, each labelled recovered or not (the data of the value calibration,
more of it). The estimate is ``{p >= p0}``; ``p0`` is chosen as the value threshold is
(``calibrate_threshold``), but on a split of the states the network was not fitted on:
on its own training states a network is more confident than it should be. The margin
is ``(p - p0) / (1 - p0)``: 1 where the guide surely recovers, 0 on the threshold.

The forward pass is numpy in float64, from plain arrays (``to_arrays``): simulator
workers rebuild it without torch and without unpickling anything, and one state per step
costs microseconds. Only the fit uses torch.
"""

from __future__ import annotations

import itertools
import re
from dataclasses import dataclass, replace

import numpy as np

from supervisor.value_estimate import Calibration, calibrate_threshold

INPUT_CLIP = 5.0
"""Standardised inputs are clipped to ``[-clip, clip]``, as the learner's normalisers do:
a state far off the data should not drive the network into extrapolation."""
STD_FLOOR = 0.01
"""A feature that never varied in the data (the goal's height on FetchPush) is not blown up."""


@dataclass(frozen=True)
class LogisticMLP:
    """``p = sigmoid(MLP((x - mean) / std))`` with ReLU hidden layers; ``x = [obs, goal]``."""

    mean: np.ndarray
    """``[obs_dim + goal_dim]``."""
    std: np.ndarray
    weights: tuple[np.ndarray, ...]
    """``[in, out]`` per layer; the last has one output, the logit."""
    biases: tuple[np.ndarray, ...]

    def logit(self, obs: np.ndarray, goal: np.ndarray) -> np.ndarray:
        x = np.concatenate([np.asarray(obs, np.float64), np.asarray(goal, np.float64)], -1)
        h = np.clip((x - self.mean) / self.std, -INPUT_CLIP, INPUT_CLIP)
        for i, (w, b) in enumerate(zip(self.weights, self.biases, strict=True)):
            h = h @ w + b
            if i < len(self.weights) - 1:
                h = np.maximum(h, 0.0)
        return h[..., 0]

    def probability(self, obs: np.ndarray, goal: np.ndarray) -> np.ndarray:
        """Batched: ``obs [B, o]``, ``goal [B, g]`` to ``[B]``."""
        z = self.logit(obs, goal)
        # exp of a negative number only: no overflow at either end.
        e = np.exp(-np.abs(z))
        return np.where(z >= 0, 1.0 / (1.0 + e), e / (1.0 + e))

    def to_arrays(self) -> dict[str, np.ndarray]:
        arrays = {"mean": self.mean.copy(), "std": self.std.copy()}
        for i, (w, b) in enumerate(zip(self.weights, self.biases, strict=True)):
            arrays[f"w{i}"], arrays[f"b{i}"] = w.copy(), b.copy()
        return arrays

    @classmethod
    def from_arrays(cls, arrays: dict[str, np.ndarray]) -> LogisticMLP:
        """The inverse of ``to_arrays``. Checks only what a forward pass needs; arrays from
        the network are checked field by field in ``service.transport.supervisor_spec`` first."""
        layers = sum(1 for k in arrays if re.fullmatch(r"w\d+", k))
        if layers == 0:
            raise ValueError("a classifier needs at least one layer")
        return cls(
            mean=np.asarray(arrays["mean"], np.float64),
            std=np.asarray(arrays["std"], np.float64),
            weights=tuple(np.asarray(arrays[f"w{i}"], np.float64) for i in range(layers)),
            biases=tuple(np.asarray(arrays[f"b{i}"], np.float64) for i in range(layers)),
        )


@dataclass(frozen=True)
class ClassifierEstimate:
    net: LogisticMLP
    threshold: float
    """``p0``: the estimate is ``{p >= p0}``."""

    def __post_init__(self) -> None:
        if not 0.0 < self.threshold < 1.0:
            raise ValueError(f"classifier threshold {self.threshold} is not in (0, 1)")

    def margin(self, obs: np.ndarray, goal: np.ndarray) -> np.ndarray:
        p = self.net.probability(obs, goal)
        return (p - self.threshold) / (1.0 - self.threshold)


@dataclass(frozen=True)
class ClassifierSettings:
    hidden: tuple[int, ...] = (64, 64)
    epochs: int = 100
    batch_size: int = 128
    learning_rate: float = 1e-3
    weight_decay: float = 1e-2
    """Adam's L2 penalty: a few thousand states do not pin down a network. 1e-2 by 5-fold
    cross-validation on FetchPush's 2000 training states of ``bench/roa_estimators.py``
    (ROC AUC 0.695 against 0.661 at 1e-4; 0.03 and up underfit)."""
    threshold_share: float = 0.25
    """Share of the states held out of the fit to choose ``p0`` on."""


@dataclass(frozen=True)
class ClassifierFit:
    """What the fit did, and the threshold's calibration on the held-out split."""

    fit_states: int
    threshold_states: int
    final_loss: float
    """Mean BCE over the fit states at the end."""
    fit_accuracy: float
    """Share of the fit states on the right side of p = 0.5."""
    calibration: Calibration
    """Of the threshold split, as ``calibrate_threshold`` gives it (threshold = ``p0``)."""


def probability_threshold(
    probabilities: np.ndarray, recovered: np.ndarray, precision: float, min_inside: int = 5
) -> Calibration:
    """``p0``: the lowest probability with at least ``precision`` of the states at or above
    it recovered (``calibrate_threshold``). ValueError when none qualifies, or when only
    states the network is certain of (p = 1 in float64) do: no margin can be scaled then."""
    calibration = calibrate_threshold(probabilities, recovered, precision, min_inside)
    if not calibration.threshold < 1.0:
        raise ValueError(
            f"only states with p = 1 have {precision:.0%} of the guide's rollouts recovering"
        )
    if not calibration.threshold > 0.0:
        # Everything qualifies, down to p = 0: the estimate is every state seen; any p0 in
        # (0, smallest positive p] is the same estimate on this data.
        positive = probabilities[probabilities > 0]
        low = float(positive.min()) if len(positive) else 0.5
        calibration = replace(calibration, threshold=low)
    return calibration


def threshold_split(n: int, share: float, seed: int) -> tuple[np.ndarray, np.ndarray]:
    """``(fit, held)``: indices of the states to fit the network on and of the ``share`` of
    them held out to choose ``p0`` on, drawn by ``seed``."""
    order = np.random.default_rng(seed).permutation(n)
    n_held = round(share * n)
    if n_held < 1 or n - n_held < 1:
        raise ValueError(f"{n} states cannot be split into a fit and a threshold split")
    return order[n_held:], order[:n_held]


def fit_network(
    obs: np.ndarray,
    goal: np.ndarray,
    recovered: np.ndarray,
    *,
    seed: int,
    settings: ClassifierSettings | None = None,
) -> tuple[LogisticMLP, float]:
    """The network fitted with BCE on all the states given, and its final mean loss.
    Deterministic given ``seed`` (and torch's thread count); torch's global generator is
    left as it was."""
    import torch

    s = settings or ClassifierSettings()
    x = np.concatenate([np.asarray(obs, np.float64), np.asarray(goal, np.float64)], -1)
    y = np.asarray(recovered, bool)
    mean = x.mean(0)
    std = np.maximum(x.std(0), STD_FLOOR)
    xs = np.clip((x - mean) / std, -INPUT_CLIP, INPUT_CLIP)
    with torch.random.fork_rng(devices=[]):
        torch.manual_seed(seed)
        sizes = [x.shape[1], *s.hidden, 1]
        layers: list[torch.nn.Module] = []
        for i, (a, b) in enumerate(itertools.pairwise(sizes)):
            layers.append(torch.nn.Linear(a, b))
            if i < len(sizes) - 2:
                layers.append(torch.nn.ReLU())
        net = torch.nn.Sequential(*layers)
        opt = torch.optim.Adam(net.parameters(), lr=s.learning_rate, weight_decay=s.weight_decay)
        xt = torch.from_numpy(xs.astype(np.float32))
        yt = torch.from_numpy(y.astype(np.float32))
        loss_fn = torch.nn.BCEWithLogitsLoss()
        batches = np.random.default_rng(seed + 1)
        for _ in range(s.epochs):
            perm = torch.from_numpy(batches.permutation(len(y)))
            for start in range(0, len(y), s.batch_size):
                idx = perm[start : start + s.batch_size]
                loss = loss_fn(net(xt[idx]).squeeze(-1), yt[idx])
                opt.zero_grad()
                loss.backward()
                opt.step()
        with torch.no_grad():
            final_loss = float(loss_fn(net(xt).squeeze(-1), yt))
    linears = [m for m in net if isinstance(m, torch.nn.Linear)]
    mlp = LogisticMLP(
        mean=mean,
        std=std,
        weights=tuple(m.weight.detach().double().numpy().T.copy() for m in linears),
        biases=tuple(m.bias.detach().double().numpy().copy() for m in linears),
    )
    return mlp, final_loss


def fit_classifier(
    obs: np.ndarray,
    goal: np.ndarray,
    recovered: np.ndarray,
    *,
    precision: float,
    seed: int,
    settings: ClassifierSettings | None = None,
) -> tuple[ClassifierEstimate, ClassifierFit]:
    """Fit the network on a random ``1 - threshold_share`` of the states, and choose ``p0``
    on the rest. Deterministic given ``seed`` (and torch's thread count). Raises
    ValueError when no threshold has the asked precision."""
    s = settings or ClassifierSettings()
    obs, goal = np.asarray(obs, np.float64), np.asarray(goal, np.float64)
    y = np.asarray(recovered, bool)
    fit, held = threshold_split(len(y), s.threshold_share, seed)
    mlp, final_loss = fit_network(obs[fit], goal[fit], y[fit], seed=seed, settings=s)
    p_fit = mlp.probability(obs[fit], goal[fit])
    calibration = probability_threshold(mlp.probability(obs[held], goal[held]), y[held], precision)
    report = ClassifierFit(
        fit_states=len(fit),
        threshold_states=len(held),
        final_loss=final_loss,
        fit_accuracy=float(((p_fit >= 0.5) == y[fit]).mean()),
        calibration=calibration,
    )
    return ClassifierEstimate(mlp, calibration.threshold), report
