"""The learned risk critic: ``Q_risk(s, a)``, the discounted probability that an unsafe
predicate fires when doing ``a`` and then following the guide (Recovery RL, Thananjeyan
et al. 2021, ``recovery_rl/qrisk.py``).

It is fitted by policy evaluation of the guide, as Q^G is, with a cost in place of the
reward: ``c = 1`` on the step where any of the task's unsafe predicates fires, else 0,
and the target ``c + (1 - c) * gamma_risk * Q_risk'(s', a_G(s'))``. A violation ends the
risk episode (no bootstrap after it); a time-limit end does not (it is no safe end); a
true terminal state, where a task has one, is safe and gets no bootstrap. Two heads,
pessimistic over them: the larger of the two judges, and the target bootstraps from the
larger of the target heads, as Recovery RL does.

The supervisor judges the learner's proposed action: the guide takes over when
``Q_risk(s, a) > eps``. As a ``RoAEstimate`` its margin after an action is
``1 - Q_risk(s, a) / eps`` (below 0 exactly when the risk exceeds ``eps``), and the
margin of a state is that of the guide's own action there, by which the guide hands back.

This module is numpy only (what a simulator worker needs); the fit, with torch, is in
``supervisor.risk_fit``.
"""

from __future__ import annotations

import re
from dataclasses import dataclass
from functools import cached_property
from typing import Any, Protocol

import numpy as np

from agent.episode import Episode
from controllers.protocols import Actor

INPUT_CLIP = 5.0
"""Standardised inputs are clipped, as the classifier's and the learner's are."""
STD_FLOOR = 0.01
"""A feature that never varied in the fit data is not blown up."""


def sigmoid(z: np.ndarray) -> np.ndarray:
    e = np.exp(-np.abs(z))  # of a negative number only: no overflow at either end
    p = 1.0 / (1.0 + e)
    return np.where(z >= 0, p, e * p)


@dataclass(frozen=True)
class RiskNet:
    """Twin heads ``sigmoid(MLP_k((x - mean) / std))``, ``x = [obs, goal, action]``, with
    stacked weights ``[heads, in, out]`` and biases ``[heads, 1, out]`` (the layout of
    ``agent.networks.TwinCritic``); float64 in numpy."""

    mean: np.ndarray
    std: np.ndarray
    weights: tuple[np.ndarray, ...]
    biases: tuple[np.ndarray, ...]

    def logits(self, obs: np.ndarray, goal: np.ndarray, action: np.ndarray) -> np.ndarray:
        """``[heads, B]``: each head's output before its logistic."""
        # What the episode loop asks every step, for B = 1, where each numpy call costs
        # microseconds whatever its size: as few calls as can be (both heads' first layer
        # in one matmul, the clip as a max and a min, in place).
        x = np.concatenate((obs, goal, action), axis=-1, dtype=np.float64)
        x = x.reshape(-1, len(self.mean))
        x -= self.mean
        x /= self.std
        np.minimum(np.maximum(x, -INPUT_CLIP, out=x), INPUT_CLIP, out=x)
        first, heads = self._first_layer
        h = (x @ first).reshape(len(x), heads, -1).transpose(1, 0, 2) + self.biases[0]
        for w, b in zip(self.weights[1:], self.biases[1:], strict=True):
            np.maximum(h, 0.0, out=h)
            h = h @ w
            h += b
        return h[..., 0]

    @cached_property
    def _first_layer(self) -> tuple[np.ndarray, int]:
        """The heads' first weights side by side, ``[in, heads * out]``, and the heads."""
        w = self.weights[0]
        return np.ascontiguousarray(w.transpose(1, 0, 2).reshape(w.shape[1], -1)), w.shape[0]

    def heads(self, obs: np.ndarray, goal: np.ndarray, action: np.ndarray) -> np.ndarray:
        """``[heads, B]``: each head's probability."""
        return sigmoid(self.logits(obs, goal, action))

    def risk(self, obs: np.ndarray, goal: np.ndarray, action: np.ndarray) -> np.ndarray:
        """``[B]``: ``Q_risk(s, a)``, the larger of the heads (pessimistic): the logistic of
        the larger logit, the logistic being increasing."""
        return sigmoid(self.logits(obs, goal, action).max(axis=0))

    def to_arrays(self) -> dict[str, np.ndarray]:
        arrays = {"mean": self.mean.copy(), "std": self.std.copy()}
        for i, (w, b) in enumerate(zip(self.weights, self.biases, strict=True)):
            arrays[f"w{i}"], arrays[f"b{i}"] = w.copy(), b.copy()
        return arrays

    @classmethod
    def from_arrays(cls, arrays: dict[str, np.ndarray]) -> RiskNet:
        """The inverse of ``to_arrays``; arrays received from the network are checked field
        by field first (``supervisor.estimators.risk``)."""
        layers = sum(1 for k in arrays if re.fullmatch(r"w\d+", k))
        if layers == 0:
            raise ValueError("a risk critic needs at least one layer")
        f64 = np.float64
        return cls(
            mean=np.asarray(arrays["mean"], f64),
            std=np.asarray(arrays["std"], f64),
            weights=tuple(np.asarray(arrays[f"w{i}"], f64) for i in range(layers)),
            biases=tuple(np.asarray(arrays[f"b{i}"], f64) for i in range(layers)),
        )


class RiskEstimate:
    """``Q_risk`` against ``eps``, as a ``RoAEstimate`` that judges actions.

    Not frozen: a run that updates its critic online swaps ``net`` after each round's
    updates (``supervisor.risk_fit.OnlineRisk``), and the supervisor in this process
    judges with the new one from the next step on."""

    def __init__(self, net: RiskNet, guide: Actor, eps: float) -> None:
        if not 0.0 < eps < 1.0:
            raise ValueError(f"risk threshold eps {eps} is not in (0, 1)")
        self.net = net
        self.guide = guide
        self.eps = eps
        self.online: LearnsOnline | None = None
        """What updates ``net`` during a run (``supervisor.risk_fit.OnlineRisk``)."""

    def risk_after(self, obs: np.ndarray, goal: np.ndarray, action: np.ndarray) -> np.ndarray:
        return self.net.risk(obs, goal, action)

    def margin_after(self, obs: np.ndarray, goal: np.ndarray, action: np.ndarray) -> np.ndarray:
        """``1 - Q_risk(s, a) / eps``: below 0 exactly when ``Q_risk(s, a) > eps``."""
        return 1.0 - self.risk_after(obs, goal, action) / self.eps

    def margin(self, obs: np.ndarray, goal: np.ndarray) -> np.ndarray:
        """The margin of the guide's own action here: how safe the state is in its hands."""
        return self.margin_and_guide_action(obs, goal)[0]

    def margin_and_guide_action(
        self, obs: np.ndarray, goal: np.ndarray
    ) -> tuple[np.ndarray, np.ndarray]:
        """``margin`` and the guide's action it judged, so a supervisor that keeps the guide
        in control acts with it instead of asking the guide a second time."""
        action = np.asarray(self.guide.act(obs, goal), np.float32)
        return self.margin_after(obs, goal, action), action

    def update_online(self, episodes: list[Episode], env_steps: int) -> dict[str, float]:
        """After a training round: learn from its transitions (``agent.training.LearnsOnline``)."""
        return {} if self.online is None else self.online.update_online(episodes, env_steps)

    def online_state(self) -> dict[str, Any]:
        return {} if self.online is None else self.online.online_state()

    def load_online_state(self, state: dict[str, Any]) -> None:
        if self.online is not None and state:
            self.online.load_online_state(state)

    def __getstate__(self) -> dict[str, Any]:
        # A copy in another process (the overlapped collector) judges with the weights it
        # was given; the online updates live where the run trains.
        return {"net": self.net, "guide": self.guide, "eps": self.eps, "online": None}

    def __setstate__(self, state: dict[str, Any]) -> None:
        self.__dict__.update(state)


class LearnsOnline(Protocol):
    def update_online(self, episodes: list[Episode], env_steps: int) -> dict[str, float]: ...

    def online_state(self) -> dict[str, Any]: ...

    def load_online_state(self, state: dict[str, Any]) -> None: ...


def risk_target(next_risk: Any, cost: Any, terminal: Any, gamma: float) -> Any:
    """``c + (1 - c) * (1 - terminal) * gamma * Q_risk'(s', a_G(s'))``: a violation is
    certain risk and ends the risk episode; a safe true terminal state adds none; any other
    step (a time-limit end included) bootstraps. Works on numpy arrays and torch tensors."""
    return cost + (1.0 - cost) * (1.0 - terminal) * gamma * next_risk


@dataclass(frozen=True)
class Transitions:
    """Steps as the risk critic learns them; leading dim ``[N]``."""

    obs: np.ndarray
    goal: np.ndarray
    action: np.ndarray
    next_obs: np.ndarray
    cost: np.ndarray
    """1.0 where an unsafe predicate fired after the step, else 0.0."""
    terminal: np.ndarray
    """1.0 where the step reached a true terminal state of the task (not a time limit)."""

    FIELDS = ("obs", "goal", "action", "next_obs", "cost", "terminal")

    def __len__(self) -> int:
        return len(self.cost)

    @classmethod
    def of_episodes(cls, episodes: list[Episode]) -> Transitions:
        def cat(parts: list[np.ndarray], width: int | None) -> np.ndarray:
            shape = (0,) if width is None else (0, width)
            return np.concatenate(parts).astype(np.float32) if parts else np.zeros(shape)

        terminal = []
        for e in episodes:
            t = np.zeros(len(e), np.float32)
            t[-1] = float(e.terminated)
            terminal.append(t)
        first = episodes[0] if episodes else None
        dims = (
            (None, None, None)
            if first is None
            else (first.obs.shape[1], first.desired_goal.shape[1], first.actions.shape[1])
        )
        return cls(
            obs=cat([e.obs[:-1] for e in episodes], dims[0]),
            goal=cat([e.desired_goal for e in episodes], dims[1]),
            action=cat([e.actions for e in episodes], dims[2]),
            next_obs=cat([e.obs[1:] for e in episodes], dims[0]),
            cost=cat([e.unsafe.astype(np.float32) for e in episodes], None),
            terminal=cat(terminal, None),
        )

    def to_arrays(self) -> dict[str, np.ndarray]:
        return {name: getattr(self, name) for name in self.FIELDS}

    @classmethod
    def from_arrays(cls, arrays: dict[str, np.ndarray]) -> Transitions:
        return cls(**{name: np.asarray(arrays[name], np.float32) for name in cls.FIELDS})


@dataclass(frozen=True)
class Threshold:
    """``eps`` and how it judged held-out (state, action) pairs: a pair is flagged when
    ``Q_risk > eps`` and is a violation when an unsafe predicate fired at or after it."""

    eps: float
    precision: float
    """Share of the flagged pairs that were violations (0 when none is flagged)."""
    recall: float
    """Share of the violations flagged."""
    f_score: float
    flagged: float
    """Share of all pairs flagged: how often the guide would take over on such data."""
    positives: float
    """Share of the pairs that were violations."""
    pairs: int


def measure_threshold(risk: np.ndarray, violation: np.ndarray, eps: float) -> Threshold:
    flagged = np.asarray(risk) > eps
    positive = np.asarray(violation, bool)
    hits = int((flagged & positive).sum())
    precision = hits / max(1, int(flagged.sum()))
    recall = hits / max(1, int(positive.sum()))
    f = 2 * precision * recall / (precision + recall) if precision + recall > 0 else 0.0
    return Threshold(
        float(eps),
        precision,
        recall,
        f,
        float(flagged.mean()),
        float(positive.mean()),
        len(positive),
    )


EPS_RANGE = (1e-3, 0.999)
"""``eps`` is chosen inside it: 0 would flag everything, 1 nothing."""


def choose_eps(risk: np.ndarray, violation: np.ndarray, recall: float | None) -> Threshold:
    """The ``eps`` with the best F-score on held-out pairs, or, with ``recall``, the
    largest (the most permissive) that still flags at least that share of the violations.
    Candidates are the midpoints between the distinct risks. Raises ValueError when the
    pairs hold no violation to measure against."""
    risk = np.asarray(risk, np.float64)
    positive = np.asarray(violation, bool)
    if not positive.any():
        raise ValueError(
            f"none of the {len(positive)} held-out pairs was a violation: nothing to choose "
            "eps by (more perturbed rollouts, or longer perturbations)"
        )
    levels = np.unique(risk)
    cuts = np.concatenate([(levels[:-1] + levels[1:]) / 2, [levels[-1] - 1e-9]])
    cuts = np.unique(np.clip(cuts, *EPS_RANGE))
    measured = [measure_threshold(risk, positive, float(c)) for c in cuts]
    if recall is None:
        return max(measured, key=lambda t: (t.f_score, t.eps))
    enough = [t for t in measured if t.recall >= recall]
    if not enough:
        best = max(t.recall for t in measured)
        raise ValueError(
            f"no eps flags {recall:.0%} of the held-out violations (at most {best:.0%})"
        )
    return max(enough, key=lambda t: t.eps)


def held_out_pairs(
    episodes: list[Episode], guide_from: list[int]
) -> tuple[Transitions, np.ndarray]:
    """The (state, action) pairs of perturbed rollouts that ``Q_risk`` speaks of: from the
    last perturbed action of each episode (``guide_from[i] - 1``; the guide acts from
    ``guide_from[i]`` on) to its first violation, each labelled by whether an unsafe
    predicate fired at or after it."""
    kept, labels = [], []
    for e, start in zip(episodes, guide_from, strict=True):
        fired = np.flatnonzero(e.unsafe)
        end = int(fired[0]) + 1 if len(fired) else len(e)
        first = min(max(0, start - 1), end - 1)
        kept.append((e, first, end))
        labels.append(np.full(end - first, len(fired) > 0, bool))
    pairs = Transitions.of_episodes([_slice(e, a, b) for e, a, b in kept])
    return pairs, np.concatenate(labels) if labels else np.zeros(0, bool)


def _slice(e: Episode, start: int, end: int) -> Episode:
    """Steps ``start .. end - 1`` of ``e`` as an episode of their own (never terminal:
    only what ``Transitions`` reads is kept)."""
    return Episode(
        episode_id=e.episode_id,
        policy_version=e.policy_version,
        obs=e.obs[start : end + 1],
        achieved_goal=e.achieved_goal[start : end + 1],
        desired_goal=e.desired_goal[start:end],
        actions=e.actions[start:end],
        rewards=e.rewards[start:end],
        terminated=False,
        success=e.success,
        unsafe=e.unsafe[start:end],
    )
