"""TD3 (Fujimoto et al. 2018): the loss terms as pure functions, and the update that applies them.

Each loss takes networks and tensors and returns ``(loss, metrics)``; a unit test can
feed it hand-built numbers. ``TD3Learner.update`` is the whole update in one place:
critic step, then every ``policy_delay`` steps the actor step and the polyak update.
"""

from __future__ import annotations

import copy
from dataclasses import dataclass

import torch

from agent.config import TD3Config
from agent.networks import Actor, TwinCritic


@dataclass(frozen=True)
class TensorBatch:
    """A minibatch ready for the networks: inputs already normalised and concatenated."""

    x: torch.Tensor
    """``[B, obs+goal]``: normalised observation and goal."""
    action: torch.Tensor
    reward: torch.Tensor
    next_x: torch.Tensor
    """``[B, obs+goal]``: normalised next observation and the same goal."""
    terminated: torch.Tensor


def td3_target(
    actor_target: Actor,
    critic_target: TwinCritic,
    batch: TensorBatch,
    *,
    gamma: float,
    target_noise: float,
    target_noise_clip: float,
    bounds: tuple[float, float] | None,
    noise: torch.Tensor | None = None,
) -> torch.Tensor:
    """Clipped double-Q target with target policy smoothing.

    ``y = r + gamma * (1 - terminated) * min_j Q'_j(s', clip(pi'(s') + eps, -1, 1))``
    with ``eps = clip(N(0, target_noise), -c, c)``; then ``y`` is clipped to ``bounds``
    (the paper clips to ``[-1/(1-gamma), 0]`` on the Fetch tasks). Time-limit ends are
    not terminal, so they bootstrap. ``noise`` may be given for tests.
    """
    with torch.no_grad():
        next_action = actor_target(batch.next_x)
        if noise is None:
            noise = torch.randn_like(next_action) * target_noise
        noise = noise.clamp(-target_noise_clip, target_noise_clip)
        next_action = (next_action + noise).clamp(-1.0, 1.0)
        next_q = critic_target(torch.cat([batch.next_x, next_action], dim=-1)).min(dim=0).values
        y = batch.reward + gamma * (1.0 - batch.terminated) * next_q
        if bounds is not None:
            y = y.clamp(bounds[0], bounds[1])
    return y


def critic_loss(
    critic: TwinCritic, batch: TensorBatch, target: torch.Tensor
) -> tuple[torch.Tensor, dict[str, torch.Tensor]]:
    """Sum over the critics of the mean squared TD error against the shared target."""
    q = critic(torch.cat([batch.x, batch.action], dim=-1))
    loss = (q - target.unsqueeze(0)).pow(2).mean(dim=1).sum()
    return loss, {"critic_loss": loss.detach(), "q_mean": q[0].detach().mean()}


def actor_loss(
    actor: Actor, critic: TwinCritic, x: torch.Tensor, action_l2: float
) -> tuple[torch.Tensor, dict[str, torch.Tensor]]:
    """``-mean Q1(s, pi(s)) + action_l2 * mean(pre_activation^2)``.

    Only the first critic is maximised (TD3). Gradients flow into the actor through
    the critic's input; the critic's weights get none.
    """
    pre = actor.pre_activation(x)
    q1 = critic.q1(torch.cat([x, torch.tanh(pre)], dim=-1), detach_weights=True)
    loss = -q1.mean() + action_l2 * pre.pow(2).mean()
    return loss, {"actor_loss": loss.detach(), "q_pi_mean": q1.detach().mean()}


class TD3Learner:
    """Networks, targets and optimisers of TD3, and the update that trains them."""

    def __init__(
        self,
        cfg: TD3Config,
        in_dim: int,
        act_dim: int,
        target_bounds: tuple[float, float] | None,
    ) -> None:
        self.cfg = cfg
        self.target_bounds = target_bounds
        self.actor = Actor(in_dim, act_dim, cfg.hidden)
        self.critic = TwinCritic(in_dim + act_dim, cfg.hidden)
        self.actor_target = copy.deepcopy(self.actor).requires_grad_(False)
        self.critic_target = copy.deepcopy(self.critic).requires_grad_(False)
        # Fused Adam: one kernel for all tensors; on this CPU it nearly doubles the
        # update rate over the foreach version. Gradients here come from autograd and are
        # contiguous (fused CPU Adam mis-updates non-contiguous ones).
        self.actor_opt = torch.optim.Adam(self.actor.parameters(), lr=cfg.actor_lr, fused=True)
        self.critic_opt = torch.optim.Adam(self.critic.parameters(), lr=cfg.critic_lr, fused=True)
        self.updates = 0
        self._online: list[torch.Tensor] = [*self.actor.parameters(), *self.critic.parameters()]
        self._targets: list[torch.Tensor] = [
            *self.actor_target.parameters(),
            *self.critic_target.parameters(),
        ]

    def update(self, batch: TensorBatch) -> dict[str, torch.Tensor]:
        """One gradient step of the critics; every ``policy_delay`` steps, one of the actor
        and a polyak step of both targets. Returns detached metric tensors."""
        cfg = self.cfg
        y = td3_target(
            self.actor_target,
            self.critic_target,
            batch,
            gamma=cfg.gamma,
            target_noise=cfg.target_noise,
            target_noise_clip=cfg.target_noise_clip,
            bounds=self.target_bounds if cfg.clip_target else None,
        )
        loss, metrics = critic_loss(self.critic, batch, y)
        self.critic_opt.zero_grad(set_to_none=True)
        loss.backward()
        self.critic_opt.step()
        self.updates += 1
        if self.updates % cfg.policy_delay == 0:
            a_loss, a_metrics = actor_loss(self.actor, self.critic, batch.x, cfg.action_l2)
            self.actor_opt.zero_grad(set_to_none=True)
            a_loss.backward()
            self.actor_opt.step()
            metrics.update(a_metrics)
            with torch.no_grad():
                torch._foreach_lerp_(self._targets, self._online, cfg.tau)
        return metrics

    def state_dict(self) -> dict:
        return {
            "actor": self.actor.state_dict(),
            "critic": self.critic.state_dict(),
            "actor_target": self.actor_target.state_dict(),
            "critic_target": self.critic_target.state_dict(),
            "actor_opt": self.actor_opt.state_dict(),
            "critic_opt": self.critic_opt.state_dict(),
            "updates": self.updates,
        }

    def load_state_dict(self, state: dict) -> None:
        self.actor.load_state_dict(state["actor"])
        self.critic.load_state_dict(state["critic"])
        self.actor_target.load_state_dict(state["actor_target"])
        self.critic_target.load_state_dict(state["critic_target"])
        self.actor_opt.load_state_dict(state["actor_opt"])
        self.critic_opt.load_state_dict(state["critic_opt"])
        self.updates = int(state["updates"])
