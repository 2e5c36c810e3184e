"""TD3 (Fujimoto et al. 2018) with the paper's BC term, written once: the targets, the
losses, Adam, the polyak step and the whole gradient step as pure functions of tensors.

Both ways of running the update call these functions. The eager update
(``td3_update: eager``, ``agent.td3_networks.TD3Networks``) runs ``unit_step`` as it is;
the compiled one (``agent.compiled_update``) hands the same ``unit_step`` to
``torch.compile``, as Acme jits the ``update_step`` it would otherwise run eagerly. What
differs between the two is how a gradient is taken (``value_and_grad``: autograd eagerly,
``torch.func`` in the graph) and the rounding inductor's fused kernels give; the maths is
this module's.

A step reads and writes a ``StepState``: the learner's parameters, targets and Adam
moments as plain tensors, updated in place. ``unit_step`` runs a unit of steps in order:
the critics' TD step each time, and where the unit says so (every ``policy_delay``
steps, ``actor_steps``) the actor's step with its BC term and the polyak step.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import Any, Protocol

import numpy as np
import torch
from torch.optim.adam import adam as torch_adam

from agent.guidance import GuidanceMethod
from agent.networks import ActorWeights, CriticWeights, Tensors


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


def return_bounds(
    reward_range: tuple[float, float] | None, gamma: float
) -> tuple[float, float] | None:
    """The returns a task can produce, ``[r_min/(1-gamma), r_max/(1-gamma)]``; None if unknown."""
    if reward_range is None:
        return None
    return reward_range[0] / (1.0 - gamma), reward_range[1] / (1.0 - gamma)


# --- the schedule: which steps move the actor, and the noise each step draws ---------------


def actor_steps(updates: int, n: int, policy_delay: int) -> np.ndarray:
    """``[n]`` bools: which of the next ``n`` updates also step the actor (and the targets),
    for a learner that has made ``updates`` so far. TD3's delayed policy update: every
    ``policy_delay``-th update."""
    return (updates + np.arange(1, n + 1)) % policy_delay == 0


def smoothing_noise(n: int, shape: torch.Size, target_noise: float) -> torch.Tensor:
    """``[n, *shape]``: the target policy smoothing noise of ``n`` steps, before its clip.

    The update's only random draw, from torch's global generator, one step after another
    (one draw of ``n`` times the size would fill the tail of each step otherwise), so a
    run repeats whichever way its update runs and however its steps are grouped."""
    return torch.stack([torch.randn(shape) * target_noise for _ in range(n)])


# --- the formulas -------------------------------------------------------------------------


def td3_target(
    actor_target: Callable[[torch.Tensor], torch.Tensor],
    critic_target: Callable[[torch.Tensor], torch.Tensor],
    batch: TensorBatch,
    noise: torch.Tensor,
    *,
    gamma: float,
    target_noise_clip: float,
    bounds: tuple[float, float] | None,
) -> torch.Tensor:
    """Clipped double-Q target with target policy smoothing.

    ``y = r + gamma * (1 - terminated) * min_j Q'_j(s', clip(pi'(s') + eps, -1, 1))``
    with ``eps = clip(noise, -c, c)`` (``noise`` is ``N(0, target_noise)``,
    ``smoothing_noise``); then ``y`` is clipped to ``bounds`` (the paper clips to
    ``[-1/(1-gamma), 0]`` on the Fetch tasks). Time-limit ends are not terminal, so they
    bootstrap. ``actor_target`` maps inputs to actions and ``critic_target`` inputs with
    actions to ``[n, B]`` values (an ``ActorWeights`` and a ``CriticWeights``, or modules).
    """
    with torch.no_grad():
        next_action = actor_target(batch.next_x)
        noise = noise.clamp(-target_noise_clip, target_noise_clip)
        next_action = (next_action + noise).clamp(-1.0, 1.0)
        next_q = critic_target(torch.cat([batch.next_x, next_action], dim=-1)).min(dim=0).values
        y = batch.reward + gamma * (1.0 - batch.terminated) * next_q
        if bounds is not None:
            y = y.clamp(bounds[0], bounds[1])
    return y


def guide_q_target(
    critic_target: Callable[[torch.Tensor], torch.Tensor],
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


def critic_loss(
    critic: Callable[[torch.Tensor], torch.Tensor], batch: TensorBatch, target: torch.Tensor
) -> tuple[torch.Tensor, dict[str, torch.Tensor]]:
    """Sum over the critics of the mean squared TD error against the shared target."""
    q = critic(torch.cat([batch.x, batch.action], dim=-1))
    loss = (q - target.unsqueeze(0)).pow(2).mean(dim=1).sum()
    return loss, {"critic_loss": loss.detach(), "q_mean": q[0].detach().mean()}


class FirstCritic(Protocol):
    """What a reference may ask of the learner's critics (a ``CriticWeights``, or a
    ``TwinCritic`` in tests)."""

    def q1(self, x: torch.Tensor) -> torch.Tensor: ...


class ActorNetwork(Protocol):
    """What the actor's loss asks of the actor (an ``ActorWeights``, or an ``Actor``)."""

    def pre_activation(self, x: torch.Tensor) -> torch.Tensor: ...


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


def bc_term(
    with_actor: tuple[bool, ...],
    guide_action: torch.Tensor | None,
    bc_weight: float,
    guidance_method: GuidanceMethod | None,
) -> GuidanceMethod | None:
    """The filter of the BC term that a unit of steps adds to its actor's loss, or None
    for none: a unit with an actor step, the guide's actions and a positive weight. So a
    zero weight (``linear`` past its end, or no guide) is exactly TD3's actor loss."""
    if not any(with_actor) or guide_action is None or bc_weight <= 0.0:
        return None
    if guidance_method is None:
        raise ValueError("a BC weight needs a guidance method")
    return guidance_method


def actor_loss(
    actor: ActorNetwork,
    critic: FirstCritic,
    x: torch.Tensor,
    action_l2: float,
    *,
    guide_action: torch.Tensor | None = None,
    bc_weight: float | torch.Tensor = 0.0,
    guidance_method: GuidanceMethod | None = None,
    q_guide: torch.Tensor | None = None,
) -> tuple[torch.Tensor, dict[str, torch.Tensor]]:
    """``-mean Q1(s, pi(s)) + action_l2 * mean(pre_activation^2) + bc_weight * L_BC``.

    Only the first critic is maximised (TD3), and only the actor learns from this loss:
    ``critic`` holds fixed weights (``CriticWeights.detached``), so gradients reach the
    actor through the critic's input alone. ``guidance_method`` None leaves the BC term out:
    the loss is then exactly TD3's. Otherwise ``guidance_method`` gives the reference the
    indicator compares ``Q1(s, pi(s))`` against, and ``q_guide`` is ``Q^G(s, a_G)`` for a
    filter that needs it.
    """
    pre = actor.pre_activation(x)
    pi = torch.tanh(pre)
    q1 = critic.q1(torch.cat([x, pi], dim=-1))
    loss = -q1.mean() + action_l2 * pre.pow(2).mean()
    metrics = {"q_pi_mean": q1.detach().mean()}
    if guidance_method is not None:
        if guide_action is None:
            raise ValueError("the BC term needs the guide's actions")
        with torch.no_grad():
            reference = guidance_method.reference(BCInputs(critic, x, guide_action, q_guide))
            mask = bc_indicator(reference, q1.detach())
        bc = bc_loss(pi, guide_action, mask)
        loss = loss + bc_weight * bc
        metrics.update(bc_loss=bc.detach(), qfilter_fraction=mask.mean())
        if reference is not None:
            metrics["q_guide_mean"] = reference.mean()
    metrics["actor_loss"] = loss.detach()
    return loss, metrics


# --- gradients, Adam and the polyak step ----------------------------------------------------


def value_and_grad(
    loss_of: Callable[[Tensors], tuple[torch.Tensor, Any]], params: Tensors
) -> tuple[Tensors, tuple[torch.Tensor, Any]]:
    """The gradient of ``loss_of(params)[0]`` with respect to ``params``, and what it
    returned: ``(grads, (loss, aux))``, the loss detached.

    The same backward formulas either way: inside ``torch.compile`` through
    ``torch.func``, which the graph traces; eagerly through autograd on leaves that share
    the parameters' storage, which costs no function transform per call."""
    if torch.compiler.is_compiling():
        grads, (loss, aux) = torch.func.grad_and_value(loss_of, has_aux=True)(params)
        return list(grads), (loss.detach(), aux)
    leaves = [p.detach().requires_grad_() for p in params]
    with torch.enable_grad():
        loss, aux = loss_of(leaves)
    return list(torch.autograd.grad(loss, leaves)), (loss.detach(), aux)


@dataclass(frozen=True)
class AdamSettings:
    """Plain Adam's constants (no weight decay, amsgrad or maximize)."""

    lr: float
    beta1: float
    beta2: float
    eps: float

    @classmethod
    def of(cls, opt: torch.optim.Adam) -> AdamSettings:
        """An optimiser's settings; refuses the variants ``adam_`` does not implement."""
        group = opt.param_groups[0]
        if len(opt.param_groups) != 1:
            raise ValueError("the TD3 update steps one parameter group per optimiser")
        if group["weight_decay"] or group["amsgrad"] or group["maximize"]:
            raise ValueError("the TD3 update implements plain Adam only")
        beta1, beta2 = group["betas"]
        return cls(float(group["lr"]), float(beta1), float(beta2), float(group["eps"]))


@dataclass(frozen=True)
class AdamMoments:
    """Adam's per-parameter state: ``exp_avg``, ``exp_avg_sq`` and ``step`` tensors."""

    exp_avg: Tensors
    exp_avg_sq: Tensors
    step: Tensors

    @classmethod
    def of(cls, opt: torch.optim.Adam) -> AdamMoments:
        """A ``torch.optim.Adam``'s own state tensors (so checkpoints stay the optimiser's),
        created as its fused version creates them where it has not stepped yet."""
        params = [p for group in opt.param_groups for p in group["params"]]
        for p in params:
            state = opt.state[p]
            if not state:
                state["step"] = torch.zeros((), dtype=torch.float32, device=p.device)
                state["exp_avg"] = torch.zeros_like(p, memory_format=torch.preserve_format)
                state["exp_avg_sq"] = torch.zeros_like(p, memory_format=torch.preserve_format)
        states = [opt.state[p] for p in params]
        return cls(
            [st["exp_avg"] for st in states],
            [st["exp_avg_sq"] for st in states],
            [st["step"] for st in states],
        )


def _fused_adam_body(
    params: list[torch.Tensor],
    grads: list[torch.Tensor],
    exp_avgs: list[torch.Tensor],
    exp_avg_sqs: list[torch.Tensor],
    steps: list[torch.Tensor],
    lr: float,
    beta1: float,
    beta2: float,
    eps: float,
) -> None:
    # torch's own Adam, fused (one kernel over every tensor): through its public
    # functional form, as ``torch.optim.Adam(fused=True).step()`` calls it.
    torch_adam(
        params,
        grads,
        exp_avgs,
        exp_avg_sqs,
        [],
        steps,
        fused=True,
        amsgrad=False,
        beta1=beta1,
        beta2=beta2,
        lr=lr,
        weight_decay=0.0,
        eps=eps,
        maximize=False,
    )


_adam_between_graphs = torch.compiler.disable(_fused_adam_body)
"""The same, where ``torch.compile`` traces the update: the fused kernel cannot be traced
(torch marks it so), and wrapped as a custom operator the graph copied every parameter and
moment around it (0.61 ms a call against 0.26 eagerly); run between the graph's pieces
instead, it costs what it costs eagerly."""


def adam_(params: Tensors, grads: Tensors, moments: AdamMoments, s: AdamSettings) -> None:
    """One step of torch's fused Adam on ``params`` in place, moments and step counts too.

    The one Adam of every update: ``torch.optim.Adam(fused=True).step()`` to the bit,
    eagerly and in the compiled update alike, which runs it between its graphs.
    Gradients must be contiguous (fused CPU Adam mis-updates others); autograd's and
    ``torch.func``'s are."""
    run = _adam_between_graphs if torch.compiler.is_compiling() else _fused_adam_body
    run(
        params,
        grads,
        moments.exp_avg,
        moments.exp_avg_sq,
        moments.step,
        s.lr,
        s.beta1,
        s.beta2,
        s.eps,
    )


def polyak_update(
    targets: Sequence[torch.Tensor], online: Sequence[torch.Tensor], tau: float
) -> None:
    """``target <- target + tau * (online - target)`` for every pair, in place."""
    with torch.no_grad():
        torch._foreach_lerp_(list(targets), list(online), tau)


# --- the gradient step ----------------------------------------------------------------------


@dataclass(frozen=True)
class StepConstants:
    """The constants a step runs with (the compiled graph is specialised to them)."""

    gamma: float
    tau: float
    target_noise_clip: float
    action_l2: float
    bounds: tuple[float, float] | None
    """The targets' clip (``return_bounds``), or None."""
    critic_adam: AdamSettings
    actor_adam: AdamSettings
    bf16: bool = False
    """The networks' matrix products in bfloat16 (``td3_precision: bf16``): weights,
    gradients, Adam and the targets stay float32, and every loss is taken in float32."""


@dataclass(frozen=True)
class StepState:
    """Every tensor a step reads and writes, aliasing the learner's own."""

    actor: Tensors
    """``Actor.parameters()`` order: ``W0, b0, W1, b1, ...``."""
    critic: Tensors
    """``TwinCritic.parameters()`` order: the weights, then the biases."""
    actor_target: Tensors
    critic_target: Tensors
    actor_moments: AdamMoments
    critic_moments: AdamMoments


def critic_step(
    s: StepState, batch: TensorBatch, noise: torch.Tensor, c: StepConstants
) -> dict[str, torch.Tensor]:
    """The TD3 target, the critics' loss, its gradient and the critics' Adam step."""
    y = td3_target(
        ActorWeights(s.actor_target, c.bf16),
        CriticWeights.of(s.critic_target, c.bf16),
        batch,
        noise,
        gamma=c.gamma,
        target_noise_clip=c.target_noise_clip,
        bounds=c.bounds,
    )

    def loss_of(params: Tensors) -> tuple[torch.Tensor, dict[str, torch.Tensor]]:
        return critic_loss(CriticWeights.of(params, c.bf16), batch, y)

    grads, (_, metrics) = value_and_grad(loss_of, s.critic)
    adam_(s.critic, grads, s.critic_moments, c.critic_adam)
    return metrics


def actor_step(
    s: StepState,
    batch: TensorBatch,
    c: StepConstants,
    guidance_method: GuidanceMethod | None,
    bc_weight: float | torch.Tensor,
) -> dict[str, torch.Tensor]:
    """``actor_loss``, its gradient, the actor's Adam step, and the polyak step of every
    target. ``guidance_method`` None leaves the BC term out."""
    critic = CriticWeights.of(s.critic, c.bf16).detached()

    def loss_of(params: Tensors) -> tuple[torch.Tensor, dict[str, torch.Tensor]]:
        return actor_loss(
            ActorWeights(params, c.bf16),
            critic,
            batch.x,
            c.action_l2,
            guide_action=batch.guide_action,
            bc_weight=bc_weight,
            guidance_method=guidance_method,
            q_guide=batch.q_guide,
        )

    grads, (_, metrics) = value_and_grad(loss_of, s.actor)
    adam_(s.actor, grads, s.actor_moments, c.actor_adam)
    polyak_update([*s.actor_target, *s.critic_target], [*s.actor, *s.critic], c.tau)
    return metrics


def unit_step(
    s: StepState,
    batch: TensorBatch,
    noise: torch.Tensor,
    bc_weight: float | torch.Tensor,
    c: StepConstants,
    with_actor: tuple[bool, ...],
    guidance_method: GuidanceMethod | None,
) -> dict[str, torch.Tensor]:
    """``len(with_actor)`` TD3 updates in order, on a stacked batch (``[K, B, ...]``) and
    its smoothing noise (``[K, B, act]``): the critics' step each time, and where
    ``with_actor[k]`` the actor's and the polyak step. Returns each metric's values over
    the steps that have it, ``[steps]``."""
    steps: dict[str, list[torch.Tensor]] = {}
    with torch.no_grad():
        for k, actor_too in enumerate(with_actor):
            one = batch_at(batch, k)
            metrics = critic_step(s, one, noise[k], c)
            if actor_too:
                metrics.update(actor_step(s, one, c, guidance_method, bc_weight))
            for name, value in metrics.items():
                steps.setdefault(name, []).append(value)
    return {name: torch.stack(values) for name, values in steps.items()}
