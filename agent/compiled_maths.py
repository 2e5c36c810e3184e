"""The TD3 update's maths as pure functions of tensors, for ``agent.compiled_update``.

The same update as the eager one in ``agent.td3``, written so that ``torch.compile`` can
trace a unit of steps (the critics' TD step each time, and every ``policy_delay`` steps
the actor's step with its BC term and the polyak step) into one graph that inductor fuses:
the gradients come from ``torch.func.grad``, Adam is written out (the formula of torch's
fused CPU Adam, bias corrections in float64 as it computes them), and every parameter,
target and Adam moment is updated in place.

With ``Hyper.bf16`` the networks' matrix products run in bfloat16 (``torch.autocast``):
weights, gradients, Adam and the targets stay float32, and every loss is taken in float32.
"""

from __future__ import annotations

from contextlib import AbstractContextManager
from dataclasses import dataclass

import torch
from torch import nn

from agent.guidance import BCFilter
from agent.td3 import BCInputs, TensorBatch, batch_at, bc_indicator, bc_loss

Tensors = list[torch.Tensor]


@dataclass(frozen=True)
class StackedCritic:
    """The twin critics as plain tensors: ``TwinCritic``'s maths on given weights."""

    weights: tuple[torch.Tensor, ...]
    """``[n, in, out]`` per layer."""
    biases: tuple[torch.Tensor, ...]
    """``[n, 1, out]`` per layer."""

    def __call__(self, x: torch.Tensor) -> torch.Tensor:
        """``x [B, in]`` to ``[n, B]``, as ``TwinCritic.forward``."""
        h = x.unsqueeze(0).expand(self.weights[0].shape[0], -1, -1)
        last = len(self.weights) - 1
        for i, (w, b) in enumerate(zip(self.weights, self.biases, strict=True)):
            h = torch.baddbmm(b, h, w)
            if i < last:
                h = torch.relu(h)
        return h.squeeze(-1)

    def q1(self, x: torch.Tensor) -> torch.Tensor:
        """``x [B, in]`` to ``[B]``: the first critic, as ``TwinCritic.q1``."""
        last = len(self.weights) - 1
        for i, (w, b) in enumerate(zip(self.weights, self.biases, strict=True)):
            x = torch.addmm(b[0], x, w[0])
            if i < last:
                x = torch.relu(x)
        return x.squeeze(-1)


def critic_of(params: Tensors) -> StackedCritic:
    """Critic parameters in ``TwinCritic.parameters()`` order: weights, then biases."""
    half = len(params) // 2
    return StackedCritic(tuple(params[:half]), tuple(params[half:]))


def actor_pre_activation(params: Tensors, x: torch.Tensor) -> torch.Tensor:
    """``Actor.pre_activation`` on parameters ``(W0, b0, W1, b1, ...)``."""
    last = len(params) // 2 - 1
    for i in range(last + 1):
        x = nn.functional.linear(x, params[2 * i], params[2 * i + 1])
        if i < last:
            x = torch.relu(x)
    return x


@dataclass(frozen=True)
class Hyper:
    """The constants a step is compiled with (a change recompiles)."""

    gamma: float
    tau: float
    target_noise_clip: float
    action_l2: float
    bounds: tuple[float, float] | None
    critic_adam: tuple[float, float, float, float]
    """``(lr, beta1, beta2, eps)``."""
    actor_adam: tuple[float, float, float, float]
    bf16: bool = False
    """The networks' matrix products in bfloat16 (``td3_precision: bf16``)."""


def matmul_precision(h: Hyper) -> AbstractContextManager[None]:
    """bfloat16 autocast for the networks' forward passes where ``h.bf16``, else nothing."""
    return torch.autocast("cpu", dtype=torch.bfloat16, enabled=h.bf16)


def adam_(
    params: Tensors,
    grads: Tensors,
    exp_avgs: Tensors,
    exp_avg_sqs: Tensors,
    steps: Tensors,
    lr: float,
    beta1: float,
    beta2: float,
    eps: float,
) -> None:
    """One Adam step in place, as torch's fused CPU kernel computes it."""
    for step in steps:
        step.add_(1.0)
    t = torch.stack(steps).to(torch.float64)
    corrections = torch.stack([lr / (1.0 - beta1**t), torch.sqrt(1.0 - beta2**t)])
    # Inductor inlines scalar maths into every consumer's loop: there the two float64
    # powers ran once per 16 elements (the compiler may not hoist them past the stores),
    # a quarter of the whole step. A reduction longer than inductor unrolls (8) gets a
    # kernel of its own, computed once; the max of equal values is exact.
    corrections = corrections.unsqueeze(-1).expand(*corrections.shape, 16).amax(dim=-1)
    for i, (p, g, m, v) in enumerate(zip(params, grads, exp_avgs, exp_avg_sqs, strict=True)):
        step_size = corrections[0, i].to(p.dtype)
        bias_correction2_sqrt = corrections[1, i].to(p.dtype)
        m.lerp_(g, 1.0 - beta1)
        v.mul_(beta2).addcmul_(g, g, value=1.0 - beta2)
        denom = v.sqrt() / bias_correction2_sqrt + eps
        p.sub_(step_size * m / denom)


@dataclass(frozen=True)
class StepState:
    """Every tensor a step reads and writes, aliasing the learner's own."""

    actor: Tensors
    critic: Tensors
    actor_target: Tensors
    critic_target: Tensors
    actor_moments: tuple[Tensors, Tensors, Tensors]
    """Adam's ``exp_avg``, ``exp_avg_sq`` and ``step`` per actor parameter."""
    critic_moments: tuple[Tensors, Tensors, Tensors]


def critic_step(
    s: StepState, batch: TensorBatch, noise: torch.Tensor, h: Hyper
) -> dict[str, torch.Tensor]:
    """The TD3 target, the critics' loss, its gradient and the critics' Adam step."""
    with matmul_precision(h):
        pre = actor_pre_activation(s.actor_target, batch.next_x).float()
    next_action = torch.tanh(pre)
    noise = noise.clamp(-h.target_noise_clip, h.target_noise_clip)
    next_action = (next_action + noise).clamp(-1.0, 1.0)
    with matmul_precision(h):
        target_q = critic_of(s.critic_target)(torch.cat([batch.next_x, next_action], dim=-1))
    target_q = target_q.float()
    y = batch.reward + h.gamma * (1.0 - batch.terminated) * target_q.min(dim=0).values
    if h.bounds is not None:
        y = y.clamp(h.bounds[0], h.bounds[1])
    xa = torch.cat([batch.x, batch.action], dim=-1)

    def loss_of(params: Tensors) -> tuple[torch.Tensor, torch.Tensor]:
        with matmul_precision(h):
            q = critic_of(params)(xa)
        q = q.float()
        return (q - y.unsqueeze(0)).pow(2).mean(dim=1).sum(), q[0].mean()

    grads, (loss, q_mean) = torch.func.grad_and_value(loss_of, has_aux=True)(s.critic)
    adam_(s.critic, grads, *s.critic_moments, *h.critic_adam)
    return {"critic_loss": loss.detach(), "q_mean": q_mean.detach()}


def actor_step(
    s: StepState,
    batch: TensorBatch,
    h: Hyper,
    bc_filter: BCFilter | None,
    bc_weight: torch.Tensor,
) -> dict[str, torch.Tensor]:
    """``agent.td3.actor_loss``, its gradient, the actor's Adam step and the polyak step.
    ``bc_filter`` None leaves the BC term out."""
    critic = critic_of([p.detach() for p in s.critic])
    reference = None
    if bc_filter is not None:
        assert batch.guide_action is not None
        reference = bc_filter.reference(
            BCInputs(critic, batch.x, batch.guide_action, batch.q_guide)
        )

    def loss_of(params: Tensors) -> tuple[torch.Tensor, dict[str, torch.Tensor]]:
        with matmul_precision(h):
            pre = actor_pre_activation(params, batch.x).float()
        pi = torch.tanh(pre)
        with matmul_precision(h):
            q1 = critic.q1(torch.cat([batch.x, pi], dim=-1))
        q1 = q1.float()
        loss = -q1.mean() + h.action_l2 * pre.pow(2).mean()
        metrics = {"q_pi_mean": q1.detach().mean()}
        if bc_filter is not None:
            assert batch.guide_action is not None
            mask = bc_indicator(reference, q1.detach())
            bc = bc_loss(pi, batch.guide_action, mask)
            loss = loss + bc_weight * bc
            metrics.update(bc_loss=bc.detach(), qfilter_fraction=mask.mean())
            if reference is not None:
                metrics["q_guide_mean"] = reference.mean()
        metrics["actor_loss"] = loss.detach()
        return loss, metrics

    grads, metrics = torch.func.grad(loss_of, has_aux=True)(s.actor)
    adam_(s.actor, grads, *s.actor_moments, *h.actor_adam)
    online, targets = [*s.actor, *s.critic], [*s.actor_target, *s.critic_target]
    for target, param in zip(targets, online, strict=True):
        target.lerp_(param, h.tau)
    return metrics


def unit_step(
    s: StepState,
    batch: TensorBatch,
    noise: torch.Tensor,
    bc_weight: torch.Tensor,
    h: Hyper,
    with_actor: tuple[bool, ...],
    bc_filter: BCFilter | None,
) -> dict[str, torch.Tensor]:
    """``len(with_actor)`` updates in order, on a stacked batch (``[K, B, ...]``) and
    noise (``[K, B, act]``): the critic step each time, and where ``with_actor[k]`` the
    actor and polyak steps. Returns each metric's values over the steps that have it."""
    steps: dict[str, list[torch.Tensor]] = {}
    with torch.no_grad():
        for k, actor_too in enumerate(with_actor):
            one = batch_at(batch, k)
            metrics = critic_step(s, one, noise[k], h)
            if actor_too:
                metrics.update(actor_step(s, one, h, bc_filter, bc_weight))
            for name, value in metrics.items():
                steps.setdefault(name, []).append(value)
    return {name: torch.stack(values) for name, values in steps.items()}
