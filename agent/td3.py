"""TD3 (Fujimoto et al. 2018) and the paper's BC term: the formulas as pure functions, and
the update that applies them.

Each target, loss and update takes networks and tensors; a unit test can feed it
hand-built numbers. ``TD3Learner.update`` is the whole update in one place: critic
step, then every ``policy_delay`` steps the actor step and the polyak update. The
filter that decides where the actor imitates the guide comes from ``agent.guidance``.
"""

from __future__ import annotations

import copy
from collections.abc import Callable
from dataclasses import dataclass
from typing import TYPE_CHECKING, Protocol

import torch

from agent.config import TD3Config
from agent.guidance import BCFilter
from agent.networks import Actor, TwinCritic

if TYPE_CHECKING:
    from agent.compiled_update import CompiledUpdate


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


def guide_q_target(
    critic_target: TwinCritic,
    next_input: torch.Tensor,
    reward: torch.Tensor,
    terminated: torch.Tensor,
    *,
    gamma: float,
    bounds: tuple[float, float] | None,
) -> torch.Tensor:
    """The policy-evaluation target of Q^G, the guide's own Q-function.

    ``y = r + gamma * (1 - terminated) * min_j Q'_j(s', a_G(s', g))``, clipped to
    ``bounds``: ``next_input`` is ``[s', g, a_G(s', g)]``, the guide's action at the next
    state, with no target policy smoothing (it evaluates the guide, it does not improve it).
    """
    with torch.no_grad():
        y = reward + gamma * (1.0 - terminated) * critic_target(next_input).min(dim=0).values
        if bounds is not None:
            y = y.clamp(*bounds)
    return y


def polyak_update(targets: list[torch.Tensor], online: list[torch.Tensor], tau: float) -> None:
    """``target <- target + tau * (online - target)`` for every pair, in place."""
    with torch.no_grad():
        torch._foreach_lerp_(targets, online, tau)


def adam_step(opt: torch.optim.Adam) -> None:
    """``opt.step()`` for a fused Adam with one parameter group, without the per-call
    bookkeeping of ``torch.optim`` (hooks, profiler ranges, state checks), which costs
    about as much as the kernel at these sizes: the same two kernels with the same
    arguments, so bit for bit the same step. Falls back to ``opt.step()`` until every
    parameter has its state (the first step creates it) and for settings it does not
    cover."""
    group = opt.param_groups[0]
    params = group["params"]
    plain = group["fused"] and not (group["amsgrad"] or group["maximize"] or group["capturable"])
    if len(opt.param_groups) != 1 or not plain or len(opt.state) != len(params):
        opt.step()
        return
    states = [opt.state[p] for p in params]
    steps = [st["step"] for st in states]
    beta1, beta2 = group["betas"]
    with torch.no_grad():
        torch._foreach_add_(steps, 1)
        torch._fused_adam_(
            params,
            [p.grad for p in params],
            [st["exp_avg"] for st in states],
            [st["exp_avg_sq"] for st in states],
            [],
            steps,
            amsgrad=False,
            lr=group["lr"],
            beta1=beta1,
            beta2=beta2,
            weight_decay=group["weight_decay"],
            eps=group["eps"],
            maximize=False,
            grad_scale=None,
            found_inf=None,
        )


def clear_grads(opt: torch.optim.Optimizer) -> None:
    """``opt.zero_grad(set_to_none=True)`` without its profiler range and hooks."""
    for group in opt.param_groups:
        for p in group["params"]:
            p.grad = None


def critic_loss(
    critic: TwinCritic, batch: TensorBatch, target: torch.Tensor
) -> tuple[torch.Tensor, dict[str, torch.Tensor]]:
    """Sum over the critics of the mean squared TD error against the shared target."""
    q = critic(torch.cat([batch.x, batch.action], dim=-1))
    loss = (q - target.unsqueeze(0)).pow(2).mean(dim=1).sum()
    return loss, {"critic_loss": loss.detach(), "q_mean": q[0].detach().mean()}


class FirstCritic(Protocol):
    """What a reference may ask of the learner's critics: ``TwinCritic``, or the compiled
    update's view of the same weights (``agent.compiled_update.StackedCritic``)."""

    def q1(self, x: torch.Tensor) -> torch.Tensor: ...


@dataclass(frozen=True)
class BCInputs:
    """What a BC filter's reference may read (see ``agent.guidance.Reference``)."""

    critic: FirstCritic
    """The learner's critics."""
    x: torch.Tensor
    guide_action: torch.Tensor
    q_guide: torch.Tensor | None
    """``Q^G(s, a_G)`` where the filter needs Q^G, else None."""

    def learner_q1(self, action: torch.Tensor) -> torch.Tensor:
        """``Q1(s, action)`` with the learner's first critic."""
        return self.critic.q1(torch.cat([self.x, action], dim=-1))


def bc_indicator(reference: torch.Tensor | None, q_actor: torch.Tensor) -> torch.Tensor:
    """``1[reference > Q1(s, pi(s))]`` as floats; all ones without a reference.

    Ties count as false: the guide must be strictly better to be imitated."""
    if reference is None:
        return torch.ones_like(q_actor)
    return (reference > q_actor).to(q_actor.dtype)


def bc_loss(
    pi_action: torch.Tensor, guide_action: torch.Tensor, mask: torch.Tensor
) -> torch.Tensor:
    """Sum over the batch of the L2 norm (not its square) of the action difference, masked."""
    return (torch.linalg.vector_norm(guide_action - pi_action, dim=-1) * mask).sum()


def actor_loss(
    actor: Actor,
    critic: TwinCritic,
    x: torch.Tensor,
    action_l2: float,
    *,
    guide_action: torch.Tensor | None = None,
    bc_weight: float = 0.0,
    bc_filter: BCFilter | None = None,
    q_guide: torch.Tensor | None = None,
) -> tuple[torch.Tensor, dict[str, torch.Tensor]]:
    """``-mean Q1(s, pi(s)) + action_l2 * mean(pre_activation^2) + bc_weight * L_BC``.

    Only the first critic is maximised (TD3). Gradients flow into the actor through
    the critic's input; the critic's weights get none. With ``bc_weight == 0`` (or no
    guide action) the loss is exactly TD3's. ``bc_filter`` gives the reference the
    indicator compares ``Q1(s, pi(s))`` against; ``q_guide`` is ``Q^G(s, a_G)`` for a
    filter that needs it.
    """
    pre = actor.pre_activation(x)
    pi = torch.tanh(pre)
    q1 = critic.q1(torch.cat([x, pi], dim=-1), detach_weights=True)
    loss = -q1.mean() + action_l2 * pre.pow(2).mean()
    metrics = {"q_pi_mean": q1.detach().mean()}
    if guide_action is not None and bc_weight > 0.0:
        if bc_filter is None:
            raise ValueError("a BC weight needs a BC filter")
        with torch.no_grad():
            reference = bc_filter.reference(BCInputs(critic, x, guide_action, q_guide))
            mask = bc_indicator(reference, q1.detach())
        bc = bc_loss(pi, guide_action, mask)
        loss = loss + bc_weight * bc
        metrics.update(bc_loss=bc.detach(), qfilter_fraction=mask.mean())
        if reference is not None:
            metrics["q_guide_mean"] = reference.mean()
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
        update: str = "eager",
        precision: str = "fp32",
    ) -> None:
        """``update`` is ``TrainConfig.td3_update``: 'eager', or 'compiled' for
        ``agent.compiled_update``; both train the same tensors the same way.
        ``precision`` is ``TrainConfig.td3_precision``: 'bf16' (the compiled update's
        matrix products in bfloat16) or 'fp32'."""
        if update not in ("eager", "compiled"):
            raise ValueError(f"td3_update must be 'eager' or 'compiled', not '{update}'")
        if precision not in ("fp32", "bf16"):
            raise ValueError(f"td3_precision must be 'fp32' or 'bf16', not '{precision}'")
        if precision == "bf16" and update != "compiled":
            raise ValueError("td3_precision 'bf16' needs td3_update 'compiled'")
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
        self.compiled: CompiledUpdate | None = None
        if update == "compiled":
            from agent.compiled_update import CompiledUpdate

            self.compiled = CompiledUpdate(self, bf16=precision == "bf16")

    def update(
        self, batch: TensorBatch, bc_weight: float = 0.0, bc_filter: BCFilter | None = None
    ) -> dict[str, torch.Tensor]:
        """One gradient step of the critics; every ``policy_delay`` steps, one of the actor
        (with the BC term when ``bc_weight > 0``) and a polyak step of both targets.
        Returns detached metric tensors."""
        if self.compiled is not None:
            # The eager update's one random draw, in its order: the smoothing noise.
            noise = torch.randn(batch.action.shape) * self.cfg.target_noise
            self.updates += 1
            with_actor = self.updates % self.cfg.policy_delay == 0
            return self.compiled(batch, noise, with_actor, bc_weight, bc_filter)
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
        clear_grads(self.critic_opt)
        loss.backward()
        adam_step(self.critic_opt)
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
            clear_grads(self.actor_opt)
            a_loss.backward()
            adam_step(self.actor_opt)
            metrics.update(a_metrics)
            polyak_update(self._targets, self._online, cfg.tau)
        return metrics

    def update_stacked(
        self, stacked: TensorBatch, bc_weight: float = 0.0, bc_filter: BCFilter | None = None
    ) -> dict[str, list[torch.Tensor]]:
        """``update`` on each of a stacked batch's minibatches (``[n, B, ...]``) in order;
        each metric's values, one tensor per step that has it, or per unit of steps that
        the compiled update runs as one graph."""
        if self.compiled is not None:
            return self._compiled_units(stacked, bc_weight, bc_filter)
        values: dict[str, list[torch.Tensor]] = {}
        for k in range(stacked.x.shape[0]):
            for name, value in self.update(batch_at(stacked, k), bc_weight, bc_filter).items():
                values.setdefault(name, []).append(value)
        return values

    def _compiled_units(
        self, stacked: TensorBatch, bc_weight: float, bc_filter: BCFilter | None
    ) -> dict[str, list[torch.Tensor]]:
        """Units of ``policy_delay`` steps in one graph each, where the counter is at a
        unit's start; single steps elsewhere."""
        from agent.compiled_update import MAX_UNIT

        assert self.compiled is not None
        delay, n, k = self.cfg.policy_delay, stacked.x.shape[0], 0
        values: dict[str, list[torch.Tensor]] = {}
        while k < n:
            size = delay if delay <= MAX_UNIT and self.updates % delay == 0 else 1
            size = size if k + size <= n else 1
            # The eager update's one random draw, step by step in its order.
            noise = torch.stack(
                [torch.randn(stacked.action.shape[1:]) * self.cfg.target_noise
                 for _ in range(size)]
            )  # fmt: skip
            with_actor = tuple((self.updates + i + 1) % delay == 0 for i in range(size))
            part = map_batch(stacked, lambda t: t[k : k + size])  # noqa: B023
            metrics = self.compiled.unit(part, noise, with_actor, bc_weight, bc_filter)
            for name, value in metrics.items():
                values.setdefault(name, []).append(value)
            self.updates += size
            k += size
        return values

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


def map_batch(batch: TensorBatch, fn: Callable[[torch.Tensor], torch.Tensor]) -> TensorBatch:
    """``fn`` applied to each of a batch's tensors."""
    return TensorBatch(
        x=fn(batch.x),
        action=fn(batch.action),
        reward=fn(batch.reward),
        next_x=fn(batch.next_x),
        terminated=fn(batch.terminated),
        guide_action=None if batch.guide_action is None else fn(batch.guide_action),
        q_guide=None if batch.q_guide is None else fn(batch.q_guide),
    )


def batch_at(stacked: TensorBatch, k: int) -> TensorBatch:
    """The ``k``-th of a stacked batch's minibatches."""
    return map_batch(stacked, lambda t: t[k])
