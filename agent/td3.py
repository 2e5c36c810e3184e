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
from agent.guidance import Filter, bc_indicator, bc_loss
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
    guide_action: torch.Tensor | None = None
    """``[B, act]``: the guide's action at ``x``'s state under its (relabelled) goal."""
    q_guide: torch.Tensor | None = None
    """``[B]``: ``Q^G(s, a_G)``, for the qfilter."""


def return_bounds(
    reward_range: tuple[float, float] | None, gamma: float
) -> tuple[float, float] | None:
    """The returns a task can produce, ``[r_min/(1-gamma), r_max/(1-gamma)]``; None if unknown."""
    if reward_range is None:
        return None
    return reward_range[0] / (1.0 - gamma), reward_range[1] / (1.0 - gamma)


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
    actor: Actor,
    critic: TwinCritic,
    x: torch.Tensor,
    action_l2: float,
    *,
    guide_action: torch.Tensor | None = None,
    bc_weight: float = 0.0,
    bc_filter: Filter = "always",
    q_guide: torch.Tensor | None = None,
) -> tuple[torch.Tensor, dict[str, torch.Tensor]]:
    """``-mean Q1(s, pi(s)) + action_l2 * mean(pre_activation^2) + bc_weight * L_BC``.

    Only the first critic is maximised (TD3). Gradients flow into the actor through
    the critic's input; the critic's weights get none. With ``bc_weight == 0`` (or no
    guide action) the loss is exactly TD3's. For ``qfilter``, ``q_guide`` is
    ``Q^G(s, a_G)``; for ``naive`` it is computed here with the learner's ``Q1``.
    """
    pre = actor.pre_activation(x)
    pi = torch.tanh(pre)
    q1 = critic.q1(torch.cat([x, pi], dim=-1), detach_weights=True)
    loss = -q1.mean() + action_l2 * pre.pow(2).mean()
    metrics = {"q_pi_mean": q1.detach().mean()}
    if guide_action is not None and bc_weight > 0.0:
        with torch.no_grad():
            if bc_filter == "naive":
                q_guide = critic.q1(torch.cat([x, guide_action], dim=-1))
            if q_guide is None and bc_filter != "always":
                raise ValueError(f"filter '{bc_filter}' needs the guide's Q-values")
            mask = bc_indicator(bc_filter, q_guide if q_guide is not None else q1, q1.detach())
        bc = bc_loss(pi, guide_action, mask)
        loss = loss + bc_weight * bc
        metrics.update(bc_loss=bc.detach(), qfilter_fraction=mask.mean())
        if q_guide is not None:
            metrics["q_guide_mean"] = q_guide.mean()
    metrics["actor_loss"] = loss.detach()
    return loss, metrics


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

    def update(
        self, batch: TensorBatch, bc_weight: float = 0.0, bc_filter: Filter = "always"
    ) -> dict[str, torch.Tensor]:
        """One gradient step of the critics; every ``policy_delay`` steps, one of the actor
        (with the BC term when ``bc_weight > 0``) and a polyak step of both targets.
        Returns detached metric tensors."""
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
            a_loss, a_metrics = actor_loss(
                self.actor,
                self.critic,
                batch.x,
                cfg.action_l2,
                guide_action=batch.guide_action,
                bc_weight=bc_weight,
                bc_filter=bc_filter,
                q_guide=batch.q_guide,
            )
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
