"""``TD3Learner.update`` as one compiled graph: forward, backward, Adam and polyak together.

The same maths as the eager update in ``agent.td3``, written as pure functions of
tensors so that ``torch.compile`` can trace a whole step (the critics' TD step, and every
``policy_delay`` steps the actor's step with its BC term and the polyak step) into one
graph that inductor fuses: the gradients come from ``torch.func.grad``, Adam is written
out (the formula of torch's fused CPU Adam, bias corrections in float64 as it computes
them), and every parameter, target and Adam moment is updated in place. The tensors are
the learner's own parameters and ``torch.optim.Adam`` state, so checkpoints are the
eager update's and either update resumes the other's.

What is not in the graph: the target policy smoothing noise is drawn eagerly from
torch's global generator in the eager update's order (so both updates draw the same
noise), and Q^G's values come in the batch, computed once per round. Rounding differs
from the eager update (inductor fuses and reorders), by about 1e-6 per step.
"""

from __future__ import annotations

import sys
import time
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import torch
from torch import nn

from agent.guidance import BCFilter
from agent.td3 import BCInputs, TD3Learner, TensorBatch, bc_indicator, bc_loss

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
    for p, g, m, v, step in zip(params, grads, exp_avgs, exp_avg_sqs, steps, strict=True):
        step.add_(1.0)
        t = step.to(torch.float64)
        step_size = (lr / (1.0 - beta1**t)).to(p.dtype)
        bias_correction2_sqrt = torch.sqrt(1.0 - beta2**t).to(p.dtype)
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
    next_action = torch.tanh(actor_pre_activation(s.actor_target, batch.next_x))
    noise = noise.clamp(-h.target_noise_clip, h.target_noise_clip)
    next_action = (next_action + noise).clamp(-1.0, 1.0)
    target_q = critic_of(s.critic_target)(torch.cat([batch.next_x, next_action], dim=-1))
    y = batch.reward + h.gamma * (1.0 - batch.terminated) * target_q.min(dim=0).values
    if h.bounds is not None:
        y = y.clamp(h.bounds[0], h.bounds[1])
    xa = torch.cat([batch.x, batch.action], dim=-1)

    def loss_of(params: Tensors) -> tuple[torch.Tensor, torch.Tensor]:
        q = critic_of(params)(xa)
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
        pre = actor_pre_activation(params, batch.x)
        pi = torch.tanh(pre)
        q1 = critic.q1(torch.cat([batch.x, pi], dim=-1))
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


def whole_step(
    s: StepState,
    batch: TensorBatch,
    noise: torch.Tensor,
    bc_weight: torch.Tensor,
    h: Hyper,
    with_actor: bool,
    bc_filter: BCFilter | None,
) -> dict[str, torch.Tensor]:
    """One update: the critic step, and with ``with_actor`` the actor and polyak steps."""
    with torch.no_grad():
        metrics = critic_step(s, batch, noise, h)
        if with_actor:
            metrics.update(actor_step(s, batch, h, bc_filter, bc_weight))
    return metrics


_COMPILED: Callable[..., dict[str, torch.Tensor]] | None = None
_SEEN: set[tuple[Any, ...]] = set()


def compiled_step() -> Callable[..., dict[str, torch.Tensor]]:
    """``whole_step`` compiled, once per process; each kind of step (critic only, with
    the actor, each BC filter) is traced and compiled on its first call."""
    global _COMPILED
    if _COMPILED is None:
        # Variants: 2 kinds of step x the filters x network shapes; the default limit (8)
        # would silently fall back to eager for the later ones.
        dynamo_config: Any = torch._dynamo.config
        dynamo_config.recompile_limit = max(dynamo_config.recompile_limit, 64)
        _COMPILED = torch.compile(whole_step, fullgraph=True, dynamic=False)
    return _COMPILED


def optimizer_moments(opt: torch.optim.Adam) -> tuple[Tensors, Tensors, Tensors]:
    """``exp_avg``, ``exp_avg_sq``, ``step`` of every parameter, created as the fused
    Adam creates them where it has not stepped yet."""
    params = [p for group in opt.param_groups for p in group["params"]]
    for p in params:
        state = opt.state[p]
        if not state:
            state["step"] = torch.zeros((), dtype=torch.float32, device=p.device)
            state["exp_avg"] = torch.zeros_like(p, memory_format=torch.preserve_format)
            state["exp_avg_sq"] = torch.zeros_like(p, memory_format=torch.preserve_format)
    states = [opt.state[p] for p in params]
    return (
        [st["exp_avg"] for st in states],
        [st["exp_avg_sq"] for st in states],
        [st["step"] for st in states],
    )


def adam_settings(opt: torch.optim.Adam) -> tuple[float, float, float, float]:
    group = opt.param_groups[0]
    if group["weight_decay"] or group["amsgrad"] or group["maximize"]:
        raise ValueError("the compiled update implements plain Adam only")
    beta1, beta2 = group["betas"]
    return float(group["lr"]), float(beta1), float(beta2), float(group["eps"])


def detached(module: nn.Module) -> Tensors:
    """The module's parameters as tensors without autograd, sharing their storage."""
    return [p.detach() for p in module.parameters()]


class CompiledUpdate:
    """Runs a ``TD3Learner``'s update through the compiled graph."""

    def __init__(self, learner: TD3Learner) -> None:
        self.learner = learner
        cfg = learner.cfg
        self.hyper = Hyper(
            gamma=cfg.gamma,
            tau=cfg.tau,
            target_noise_clip=cfg.target_noise_clip,
            action_l2=cfg.action_l2,
            bounds=learner.target_bounds if cfg.clip_target else None,
            critic_adam=adam_settings(learner.critic_opt),
            actor_adam=adam_settings(learner.actor_opt),
        )
        # Parameters are loaded in place (load_state_dict copies into them), so these
        # views stay the learner's; the optimisers' state is read at every step, since
        # loading an optimiser's state replaces its tensors.
        self.params = tuple(
            detached(m)
            for m in (learner.actor, learner.critic, learner.actor_target, learner.critic_target)
        )
        self.compile_seconds = 0.0
        """Time spent compiling so far in this learner (0 where the graphs were compiled
        for another learner of the same shapes in this process)."""

    def state(self) -> StepState:
        actor, critic, actor_target, critic_target = self.params
        return StepState(
            actor,
            critic,
            actor_target,
            critic_target,
            optimizer_moments(self.learner.actor_opt),
            optimizer_moments(self.learner.critic_opt),
        )

    def __call__(
        self,
        batch: TensorBatch,
        noise: torch.Tensor,
        with_actor: bool,
        bc_weight: float,
        bc_filter: BCFilter | None,
    ) -> dict[str, torch.Tensor]:
        """One update; ``noise`` is the target smoothing noise before its clip."""
        use_bc = with_actor and batch.guide_action is not None and bc_weight > 0.0
        if use_bc and bc_filter is None:
            raise ValueError("a BC weight needs a BC filter")
        return self._run(
            self.state(), batch, noise, with_actor, bc_weight, bc_filter if use_bc else None
        )

    def _run(
        self,
        state: StepState,
        batch: TensorBatch,
        noise: torch.Tensor,
        with_actor: bool,
        bc_weight: float,
        bc_filter: BCFilter | None,
    ) -> dict[str, torch.Tensor]:
        kind = (with_actor, None if bc_filter is None else bc_filter.name, batch.x.shape)
        first = kind not in _SEEN
        if first:
            what = "critics" if not with_actor else "critics, actor and targets"
            bc = "" if bc_filter is None else f", BC filter '{bc_filter.name}'"
            print(f"compiling the TD3 update ({what}{bc}) ...", file=sys.stderr, flush=True)
        started = time.perf_counter()
        weight = torch.tensor(bc_weight, dtype=torch.float32)
        metrics = compiled_step()(state, batch, noise, weight, self.hyper, with_actor, bc_filter)
        if first:
            _SEEN.add(kind)
            seconds = time.perf_counter() - started
            self.compile_seconds += seconds
            print(f"compiled the TD3 update in {seconds:.1f} s", file=sys.stderr, flush=True)
        return metrics

    def warm_up(self, batch_size: int, bc_filter: BCFilter | None, guide_q: bool) -> None:
        """Compile the critics' step and the actor's (with ``bc_filter``'s BC term, or
        none) now, on copies: the learner's weights, Adam state and RNG are untouched."""
        actor, critic, actor_target, critic_target = ([t.clone() for t in p] for p in self.params)
        scratch = StepState(
            actor,
            critic,
            actor_target,
            critic_target,
            _cloned(optimizer_moments(self.learner.actor_opt)),
            _cloned(optimizer_moments(self.learner.critic_opt)),
        )
        in_dim = self.params[0][0].shape[1]
        act_dim = self.params[0][-1].shape[0]
        # Distinct tensors: inputs that alias one another would compile another graph.
        batch = TensorBatch(
            x=torch.zeros(batch_size, in_dim),
            action=torch.zeros(batch_size, act_dim),
            reward=torch.zeros(batch_size),
            next_x=torch.zeros(batch_size, in_dim),
            terminated=torch.zeros(batch_size),
            guide_action=None if bc_filter is None else torch.zeros(batch_size, act_dim),
            q_guide=torch.zeros(batch_size) if guide_q else None,
        )
        noise = torch.zeros(batch_size, act_dim)
        self._run(scratch, batch, noise, False, 0.0, None)
        self._run(scratch, batch, noise, True, 1.0, bc_filter)


def _cloned(moments: tuple[Tensors, Tensors, Tensors]) -> tuple[Tensors, Tensors, Tensors]:
    exp_avg, exp_avg_sq, step = moments
    return [t.clone() for t in exp_avg], [t.clone() for t in exp_avg_sq], [t.clone() for t in step]
