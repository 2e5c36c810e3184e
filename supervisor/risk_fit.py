"""Fitting the risk critic (``supervisor.risk_critic``) with torch: policy evaluation of the guide
with the cost in place of the reward, first on perturbed guide rollouts, then online
from every training transition of a run (``OnlineRisk``).

Imported by the learner's process only: a simulator worker runs ``supervisor.risk_critic``'s
numpy forward pass and never needs torch.
"""

from __future__ import annotations

import copy
import time
from collections.abc import Callable
from dataclasses import dataclass, replace
from typing import Any

import numpy as np
import torch

from agent.episode import Episode
from agent.networks import TwinCritic
from agent.td3 import polyak_update
from controllers.protocols import Actor
from supervisor.risk_critic import STD_FLOOR, RiskEstimate, RiskNet, Transitions, risk_target

ONLINE_SEED = 0x715C
"""Online minibatches are drawn from ``(seed, ONLINE_SEED, env_steps)``: reproducible on
resume without a generator in the checkpoint."""
SAMPLE_CHUNK = 100
"""Minibatches sampled, and their next guide actions computed, at a time."""


@dataclass(frozen=True)
class RiskSettings:
    """How the critic learns (``agent.supervisor_config.RiskSupervisorConfig`` sets them)."""

    gamma: float = 0.9
    hidden: tuple[int, ...] = (128, 128)
    batch_size: int = 256
    learning_rate: float = 1e-3
    tau: float = 0.005


class RiskBuffer:
    """A ring of ``Transitions``: the perturbed rollouts the critic was fitted on, then every
    training transition of the run, the oldest overwritten first."""

    def __init__(self, capacity: int, obs_dim: int, goal_dim: int, act_dim: int) -> None:
        widths = {"obs": obs_dim, "goal": goal_dim, "action": act_dim, "next_obs": obs_dim}
        self.arrays = {
            name: np.zeros((capacity, widths[name]) if name in widths else capacity, np.float32)
            for name in Transitions.FIELDS
        }
        self.capacity, self.position, self.size = capacity, 0, 0

    def add(self, t: Transitions) -> None:
        n = len(t)
        if n > self.capacity:
            t = Transitions(**{k: v[-self.capacity :] for k, v in t.to_arrays().items()})
            n = self.capacity
        index = (self.position + np.arange(n)) % self.capacity
        for name, values in t.to_arrays().items():
            self.arrays[name][index] = values
        self.position = int((self.position + n) % self.capacity)
        self.size = min(self.capacity, self.size + n)

    def sample(self, rng: np.random.Generator, count: int) -> Transitions:
        if self.size == 0:
            raise RuntimeError("the risk critic's buffer is empty")
        i = rng.integers(0, self.size, count)
        return Transitions(**{name: a[i] for name, a in self.arrays.items()})

    @property
    def costs(self) -> int:
        return int(self.arrays["cost"][: self.size].sum())

    def state_dict(self) -> dict[str, Any]:
        state: dict[str, Any] = {k: a[: self.size].copy() for k, a in self.arrays.items()}
        state["counters"] = np.array([self.position, self.size])
        return state

    def load_state_dict(self, state: dict[str, Any]) -> None:
        self.position, self.size = (int(v) for v in np.asarray(state["counters"]))
        for name, a in self.arrays.items():
            stored = np.asarray(state[name], np.float32)
            if stored.shape[1:] != a.shape[1:] or len(stored) != self.size:
                raise ValueError(f"risk buffer {name} has shape {stored.shape}")
            a[: self.size] = stored


class RiskNetworks:
    """The twin critic (logits), its target, Adam, and fixed input statistics."""

    def __init__(self, mean: np.ndarray, std: np.ndarray, settings: RiskSettings) -> None:
        self.settings = settings
        self.mean, self.std = np.asarray(mean, np.float64), np.asarray(std, np.float64)
        self.critic = TwinCritic(len(self.mean), settings.hidden, 2)
        self.target = copy.deepcopy(self.critic).requires_grad_(False)
        self.opt = torch.optim.Adam(self.critic.parameters(), lr=settings.learning_rate, fused=True)

    @classmethod
    def for_data(cls, data: Transitions, settings: RiskSettings) -> RiskNetworks:
        x = np.concatenate([data.obs, data.goal, data.action], -1).astype(np.float64)
        return cls(x.mean(0), np.maximum(x.std(0), STD_FLOOR), settings)

    @classmethod
    def of_net(cls, net: RiskNet, settings: RiskSettings) -> RiskNetworks:
        """A learner that continues from ``net`` (its target a copy of it), of its sizes."""
        hidden = tuple(int(w.shape[2]) for w in net.weights[:-1])
        made = cls(net.mean, net.std, replace(settings, hidden=hidden))
        state = {
            f"weights.{i}": torch.from_numpy(w.astype(np.float32))
            for i, w in enumerate(net.weights)
        }
        state.update(
            {
                f"biases.{i}": torch.from_numpy(b.astype(np.float32))
                for i, b in enumerate(net.biases)
            }
        )
        made.critic.load_state_dict(state)
        made.target.load_state_dict(state)
        return made

    def inputs(self, obs: np.ndarray, goal: np.ndarray, action: np.ndarray) -> torch.Tensor:
        x = np.concatenate([obs, goal, action], -1).astype(np.float64)
        x = np.clip((x - self.mean) / self.std, -5.0, 5.0)
        return torch.from_numpy(x.astype(np.float32))

    def net(self) -> RiskNet:
        f64 = np.float64
        return RiskNet(
            self.mean.copy(),
            self.std.copy(),
            tuple(w.detach().numpy().astype(f64) for w in self.critic.weights),
            tuple(b.detach().numpy().astype(f64) for b in self.critic.biases),
        )

    def train(
        self,
        data: RiskBuffer,
        guide: Actor,
        steps: int,
        rng: np.random.Generator,
        on_steps: Callable[[int], object] | None = None,
    ) -> list[float]:
        """``steps`` updates on minibatches of ``data``; every hundredth loss. ``on_steps``
        hears how many were done, a chunk at a time (a progress bar)."""
        losses: list[float] = []
        bs = self.settings.batch_size
        for start in range(0, steps, SAMPLE_CHUNK):
            n = min(SAMPLE_CHUNK, steps - start)
            b = data.sample(rng, n * bs)
            next_action = np.asarray(guide.act(b.next_obs, b.goal), np.float32)
            x = self.inputs(b.obs, b.goal, b.action).reshape(n, bs, -1)
            nx = self.inputs(b.next_obs, b.goal, next_action).reshape(n, bs, -1)
            cost = torch.from_numpy(b.cost).reshape(n, bs)
            terminal = torch.from_numpy(b.terminal).reshape(n, bs)
            for k in range(n):
                loss = self.step(x[k], nx[k], cost[k], terminal[k])
                if (start + k) % 100 == 0:
                    losses.append(loss)
            if on_steps is not None:
                on_steps(n)
        return losses

    def step(
        self, x: torch.Tensor, nx: torch.Tensor, cost: torch.Tensor, terminal: torch.Tensor
    ) -> float:
        """One update: binary cross-entropy of both heads against the pessimistic target."""
        with torch.no_grad():
            next_risk = torch.sigmoid(self.target(nx)).max(dim=0).values
            y = risk_target(next_risk, cost, terminal, self.settings.gamma)
        logits = self.critic(x)
        loss = torch.nn.functional.binary_cross_entropy_with_logits(
            logits, y.expand_as(logits), reduction="mean"
        )
        self.opt.zero_grad(set_to_none=True)
        loss.backward()
        self.opt.step()
        polyak_update(
            list(self.target.parameters()), list(self.critic.parameters()), self.settings.tau
        )
        return float(loss.detach())

    def state_dict(self) -> dict[str, Any]:
        return {
            "critic": self.critic.state_dict(),
            "target": self.target.state_dict(),
            "opt": self.opt.state_dict(),
        }

    def load_state_dict(self, state: dict[str, Any]) -> None:
        self.critic.load_state_dict(state["critic"])
        self.target.load_state_dict(state["target"])
        self.opt.load_state_dict(state["opt"])


def fit_risk(
    data: Transitions,
    guide: Actor,
    settings: RiskSettings,
    gradient_steps: int,
    seed: int,
    on_steps: Callable[[int], object] | None = None,
) -> tuple[RiskNetworks, list[float]]:
    """Policy evaluation of ``guide`` for the cost on ``data``; the learner and its losses.

    On one thread: for networks this small a second one only waits on the first (on this
    project's two busy cores, 200 steps took 48 s with two threads, 3.4 s with one)."""
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        torch.manual_seed(seed)
        rng = np.random.default_rng([seed, ONLINE_SEED])
        learner = RiskNetworks.for_data(data, settings)
        buffer = RiskBuffer(len(data), *(a.shape[1] for a in (data.obs, data.goal, data.action)))
        buffer.add(data)
        return learner, learner.train(buffer, guide, gradient_steps, rng, on_steps)
    finally:
        torch.set_num_threads(threads)


class OnlineRisk:
    """The risk critic of a supervised run, updated every round from the round's training
    transitions (the learner's own and the guide's), on a buffer that starts with the
    rollouts it was fitted on. After each round's updates the run's ``RiskEstimate`` judges
    with the new weights (``agent.training.LearnsOnline``)."""

    def __init__(
        self,
        estimate: RiskEstimate,
        fitted_on: Transitions,
        settings: RiskSettings,
        steps_per_round: int,
        capacity: int,
        seed: int,
    ) -> None:
        self.estimate, self.settings = estimate, settings
        self.steps_per_round, self.seed = steps_per_round, seed
        self.learner = RiskNetworks.of_net(estimate.net, settings)
        dims = (fitted_on.obs.shape[1], fitted_on.goal.shape[1], fitted_on.action.shape[1])
        self.buffer = RiskBuffer(capacity, *dims)
        self.buffer.add(fitted_on)

    def update_online(self, episodes: list[Episode], env_steps: int) -> dict[str, float]:
        """Store the round's transitions, train, and hand the estimate the new weights;
        the round's ``risk_*`` metrics."""
        started = time.perf_counter()
        new = Transitions.of_episodes(episodes)
        if len(new):
            self.buffer.add(new)
        rng = np.random.default_rng([self.seed, ONLINE_SEED, env_steps])
        losses = self.learner.train(self.buffer, self.estimate.guide, self.steps_per_round, rng)
        self.estimate.net = self.learner.net()
        risk = self.estimate.risk_after(new.obs, new.goal, new.action) if len(new) else None
        row: dict[str, float] = {
            "risk_buffer_costs": self.buffer.costs,
            "risk_seconds": round(time.perf_counter() - started, 4),
        }
        if losses:
            row["risk_loss"] = losses[-1]
        if risk is not None:
            row["risk_mean"] = float(risk.mean())
            row["risk_flagged"] = float((risk > self.estimate.eps).mean())
        return row

    def online_state(self) -> dict[str, Any]:
        return {"learner": self.learner.state_dict(), "buffer": self.buffer.state_dict()}

    def load_online_state(self, state: dict[str, Any]) -> None:
        buffer = {k: np.asarray(v) for k, v in state["buffer"].items()}
        self.buffer.load_state_dict(buffer)
        self.learner.load_state_dict(state["learner"])
        self.estimate.net = self.learner.net()
