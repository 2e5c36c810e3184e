"""Q^G, the guide's own Q-function (Bøhn et al., Sec. III-B), by policy evaluation.

Fitted before training on rollouts of the guide with exploration noise, so that it
means something off the guide's action too: TD targets use the guide's action at the
next state (``agent.td3.guide_q_target``), with HER relabelling, and
the guide's action is recomputed for the relabelled goal. The result is kept static:
``qfilter`` compares against it, and the learner's critics may start as copies of it.
"""

from __future__ import annotations

import copy
import re
from dataclasses import dataclass

import numpy as np
import torch

from agent.config import TrainConfig
from agent.episode import Episode
from agent.networks import CriticWeights, TwinCritic
from agent.normalizer import Normalizer
from agent.progress import FITTING_QG, ProgressFn, no_progress
from agent.replay import HerReplayBuffer
from agent.td3 import (
    AdamMoments,
    AdamSettings,
    TensorBatch,
    adam_,
    critic_loss,
    guide_q_target,
    polyak_update,
    return_bounds,
    value_and_grad,
)
from controllers.protocols import Actor, TaskShape


@dataclass
class GuideQ:
    """The fitted twin critic of the guide and the normalisers it was fitted with."""

    critic: TwinCritic
    obs_norm: Normalizer
    goal_norm: Normalizer

    def inputs(self, obs: np.ndarray, goal: np.ndarray) -> torch.Tensor:
        x = np.concatenate([self.obs_norm.normalize(obs), self.goal_norm.normalize(goal)], -1)
        return torch.from_numpy(x)

    def q(self, obs: np.ndarray, goal: np.ndarray, action: np.ndarray) -> torch.Tensor:
        """``Q^G(s, a)`` (first head), batched over any leading dims."""
        with torch.no_grad():
            x = torch.cat([self.inputs(obs, goal), torch.from_numpy(action)], dim=-1)
            return self.critic.q1_inference(x.reshape(-1, x.shape[-1])).reshape(action.shape[:-1])

    def state_dict(self) -> dict:
        return {
            "critic": self.critic.state_dict(),
            "obs_norm": self.obs_norm.state_dict(),
            "goal_norm": self.goal_norm.state_dict(),
        }

    def to_arrays(self) -> dict[str, np.ndarray]:
        """Flat named arrays, for simulator workers: they rebuild Q^G with ``from_arrays``
        rather than unpickle anything from the network."""
        arrays: dict[str, np.ndarray] = {}
        for i, (w, b) in enumerate(zip(self.critic.weights, self.critic.biases, strict=True)):
            arrays[f"w{i}"] = w.detach().numpy().copy()
            arrays[f"b{i}"] = b.detach().numpy().copy()
        for name, norm in (("obs", self.obs_norm), ("goal", self.goal_norm)):
            arrays[f"{name}_sum"] = norm.sum.copy()
            arrays[f"{name}_sumsq"] = norm.sumsq.copy()
            arrays[f"{name}_count"] = np.array(norm.count, np.int64)
            arrays[f"{name}_eps"] = np.array(norm.eps, np.float64)
            arrays[f"{name}_clip"] = np.array(norm.clip, np.float64)
        return arrays

    @classmethod
    def from_arrays(cls, arrays: dict[str, np.ndarray]) -> GuideQ:
        """The inverse of ``to_arrays``; the sizes are read from the arrays' shapes.
        Raises ValueError (or KeyError for a missing array) on arrays that do not fit."""
        layers = sum(1 for k in arrays if re.fullmatch(r"w\d+", k))
        weights = [np.asarray(arrays[f"w{i}"], np.float32) for i in range(layers)]
        biases = [np.asarray(arrays[f"b{i}"], np.float32) for i in range(layers)]
        if not weights or any(w.ndim != 3 for w in weights):
            raise ValueError("Q^G needs at least one stacked [n, in, out] weight")
        n, in_dim = weights[0].shape[:2]
        hidden = tuple(w.shape[2] for w in weights[:-1])
        critic = TwinCritic(in_dim, hidden, n)
        state = {f"weights.{i}": torch.from_numpy(w) for i, w in enumerate(weights)}
        state.update({f"biases.{i}": torch.from_numpy(b) for i, b in enumerate(biases)})
        try:
            critic.load_state_dict(state)
        except RuntimeError as exc:  # a shape that does not chain
            raise ValueError(f"Q^G's weights do not fit together: {exc}") from None
        norms = []
        for name in ("obs", "goal"):
            total = np.asarray(arrays[f"{name}_sum"], np.float64)
            norm = Normalizer(
                len(total), float(arrays[f"{name}_eps"]), float(arrays[f"{name}_clip"])
            )
            norm.load_state_dict(
                {"sum": total, "sumsq": arrays[f"{name}_sumsq"], "count": arrays[f"{name}_count"]}
            )
            norms.append(norm)
        return cls(critic, norms[0], norms[1])

    @classmethod
    def from_state_dict(cls, state: dict, cfg: TrainConfig, task: TaskShape) -> GuideQ:
        made = cls.empty(cfg, task)
        made.critic.load_state_dict(state["critic"])
        made.obs_norm.load_state_dict(state["obs_norm"])
        made.goal_norm.load_state_dict(state["goal_norm"])
        return made

    @classmethod
    def empty(cls, cfg: TrainConfig, task: TaskShape) -> GuideQ:
        rc = cfg.replay
        return cls(
            critic=TwinCritic(task.obs_dim + task.goal_dim + task.act_dim, cfg.td3.hidden),
            obs_norm=Normalizer(task.obs_dim, rc.normalizer_eps, rc.normalizer_clip),
            goal_norm=Normalizer(task.goal_dim, rc.normalizer_eps, rc.normalizer_clip),
        )


def fit_guide_q(
    cfg: TrainConfig,
    task: TaskShape,
    guide: Actor,
    episodes: list[Episode],
    gradient_steps: int,
    seed: int,
    on_progress: ProgressFn = no_progress,
) -> tuple[GuideQ, list[float]]:
    """Policy evaluation of ``guide`` on ``episodes``; returns Q^G and its loss curve.
    ``on_progress`` hears of every gradient step (``FITTING_QG``)."""
    torch.set_flush_denormal(True)  # as for the learner: denormal Adam state is slow on CPUs
    torch.manual_seed(seed)
    rng = np.random.default_rng(np.random.SeedSequence([seed, 0x0960]))
    qg = GuideQ.empty(cfg, task)
    steps = sum(len(e) for e in episodes)
    buffer = HerReplayBuffer(
        max(steps, 1000),
        task.obs_dim,
        task.goal_dim,
        task.act_dim,
        task.reward_fn,
        cfg.replay.her_k,
    )
    for e in episodes:
        buffer.add(e)
        qg.obs_norm.update(e.obs)
        qg.goal_norm.update(e.desired_goal)
        qg.goal_norm.update(e.achieved_goal)
    gamma = cfg.td3.gamma
    bounds = return_bounds(task.reward_range, gamma) if cfg.td3.clip_target else None
    target = copy.deepcopy(qg.critic).requires_grad_(False)
    opt = torch.optim.Adam(qg.critic.parameters(), lr=cfg.td3.critic_lr, fused=True)
    settings = AdamSettings.of(opt)
    online: list[torch.Tensor] = [p.detach() for p in qg.critic.parameters()]
    targets: list[torch.Tensor] = list(target.parameters())
    losses: list[float] = []
    chunk = 1000  # sample and normalise a thousand minibatches at a time
    on_progress(FITTING_QG, 0, gradient_steps)
    for start in range(0, gradient_steps, chunk):
        n = min(chunk, gradient_steps - start)
        b = buffer.sample(cfg.td3.batch_size, rng, n_batches=n)
        next_action = guide.act(
            b.next_obs.reshape(-1, task.obs_dim), b.goal.reshape(-1, task.goal_dim)
        ).reshape(b.action.shape)
        x, action = qg.inputs(b.obs, b.goal), torch.from_numpy(b.action)
        nx = torch.cat(
            [qg.inputs(b.next_obs, b.goal), torch.from_numpy(np.asarray(next_action, np.float32))],
            -1,
        )
        reward = torch.from_numpy(b.reward)
        terminated = torch.from_numpy(b.terminated)
        for k in range(n):
            # Policy evaluation: the target bootstraps at the guide's next action; the loss
            # is TD3's critic loss.
            y = guide_q_target(target, nx[k], reward[k], terminated[k], gamma=gamma, bounds=bounds)
            batch = TensorBatch(x[k], action[k], reward[k], nx[k, :, : x.shape[-1]], terminated[k])
            grads, (loss, _) = value_and_grad(
                lambda params: critic_loss(CriticWeights.of(params), batch, y),  # noqa: B023
                online,
            )
            adam_(online, grads, AdamMoments.of(opt), settings)
            polyak_update(targets, online, cfg.td3.tau)
            if k % 100 == 0:
                losses.append(float(loss.detach()))
            on_progress(FITTING_QG, start + k + 1, gradient_steps)
    return qg, losses


VALUE_TAIL_TOLERANCE = 0.5
"""The largest discounted return (in reward units) that a quality rollout may leave out."""


def value_horizon(
    gamma: float, reward_bound: float = 1.0, tol: float = VALUE_TAIL_TOLERANCE
) -> int:
    """Steps after which the discounted tail ``gamma^H * r_max / (1 - gamma)`` is below ``tol``.

    The TD targets bootstrap through the task's time limit (a truncation is not an end),
    so Q^G predicts the return over an unbounded horizon: 228 steps for gamma 0.98. A
    return cut at the time limit (50 steps for Fetch) would leave out up to
    ``-gamma^50 / (1 - gamma) = -18.2`` for every pair the guide has not solved by then.
    """
    if not 0.0 < gamma < 1.0:
        raise ValueError(f"gamma must lie in (0, 1), not {gamma}")
    return max(1, int(np.ceil(np.log(tol * (1.0 - gamma) / reward_bound) / np.log(gamma))))


@dataclass(frozen=True)
class GuideQQuality:
    """Predicted V^G(s0) = Q^G(s0, a_G(s0)) against the guide's Monte-Carlo return."""

    mean_error: float
    """Mean of predicted minus actual discounted return over the test pairs."""
    mean_abs_error: float
    correlation: float
    predicted_mean: float
    actual_mean: float


def guide_q_quality(
    qg: GuideQ, guide: Actor, test_episodes: list[Episode], gamma: float
) -> GuideQQuality:
    """Compares against each episode's whole discounted return: run the episodes over
    ``value_horizon(gamma)`` steps, past the task's time limit, for a like-for-like figure."""
    obs0 = np.stack([e.obs[0] for e in test_episodes])
    goal0 = np.stack([e.desired_goal[0] for e in test_episodes])
    predicted = qg.q(obs0, goal0, np.asarray(guide.act(obs0, goal0), np.float32)).numpy()
    actual = np.array([(gamma ** np.arange(len(e))) @ e.rewards for e in test_episodes])
    error = predicted - actual
    both_vary = np.std(predicted) > 0 and np.std(actual) > 0
    return GuideQQuality(
        mean_error=float(error.mean()),
        mean_abs_error=float(np.abs(error).mean()),
        correlation=float(np.corrcoef(predicted, actual)[0, 1]) if both_vary else float("nan"),
        predicted_mean=float(predicted.mean()),
        actual_mean=float(actual.mean()),
    )
