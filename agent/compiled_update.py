"""``TD3Learner.update`` as compiled graphs: forward, backward, Adam and polyak together.

The maths is ``agent.compiled_maths``; this module compiles it and runs it on a learner's
own parameters and ``torch.optim.Adam`` state, so checkpoints are the eager update's and
either update resumes the other's. One graph per kind of unit: a single step (critics
only, or with the actor), and ``policy_delay`` steps in one graph (the critics' steps and
the last one's actor and polyak steps), which a round runs through
(``TD3Learner.update_stacked``) so that the per-call costs (dynamo's guards, the wrapper's
buffers and copies) are paid once per unit.

What is not in the graph: the target policy smoothing noise is drawn eagerly from
torch's global generator in the eager update's order (so both updates draw the same
noise), and Q^G's values come in the batch, computed once per round. Rounding differs
from the eager update (inductor fuses and reorders), by about 1e-6 per step.
"""

from __future__ import annotations

import sys
import time
from collections.abc import Callable
from typing import Any

import torch
from torch import nn

from agent.compiled_maths import Hyper, StepState, Tensors, unit_step
from agent.guidance import BCFilter
from agent.td3 import TD3Learner, TensorBatch, map_batch

MAX_UNIT = 4
"""Longest unit of steps traced into one graph (``policy_delay`` up to this)."""

INDUCTOR_OPTIONS: tuple[tuple[str, Any], ...] = (("cpp_wrapper", True),)
"""The graph's driver in C++ rather than Python (its ~40 kernel calls and buffers): 1.05
to 1.16x the steps per CPU second of the Python driver at the paper's sizes, for about a
third more compile time."""

_COMPILED: dict[tuple[tuple[str, Any], ...], Callable[..., dict[str, torch.Tensor]]] = {}
_SEEN: set[tuple[Any, ...]] = set()


def compiled_unit(
    options: tuple[tuple[str, Any], ...] = (),
) -> Callable[..., dict[str, torch.Tensor]]:
    """``unit_step`` compiled, once per process and inductor ``options``; each kind of unit
    (its steps, each BC filter, each precision) is traced and compiled on its first call."""
    if options not in _COMPILED:
        # Variants: kinds of unit x the filters x network shapes x precisions; the default
        # limit (8) would silently fall back to eager for the later ones.
        dynamo_config: Any = torch._dynamo.config
        dynamo_config.recompile_limit = max(dynamo_config.recompile_limit, 64)
        _COMPILED[options] = torch.compile(
            unit_step, fullgraph=True, dynamic=False, options=dict(options) or None
        )
    return _COMPILED[options]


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

    def __init__(
        self,
        learner: TD3Learner,
        bf16: bool = False,
        options: tuple[tuple[str, Any], ...] = INDUCTOR_OPTIONS,
    ) -> None:
        """``bf16``: the networks' matrix products in bfloat16; ``options``: inductor's
        (for measuring them)."""
        self.learner = learner
        self.options = options
        cfg = learner.cfg
        self.hyper = Hyper(
            gamma=cfg.gamma,
            tau=cfg.tau,
            target_noise_clip=cfg.target_noise_clip,
            action_l2=cfg.action_l2,
            bounds=learner.target_bounds if cfg.clip_target else None,
            critic_adam=adam_settings(learner.critic_opt),
            actor_adam=adam_settings(learner.actor_opt),
            bf16=bf16,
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
        stacked = map_batch(batch, lambda t: t.unsqueeze(0))
        metrics = self.unit(stacked, noise.unsqueeze(0), (with_actor,), bc_weight, bc_filter)
        return {name: value[0] for name, value in metrics.items()}

    def unit(
        self,
        batch: TensorBatch,
        noise: torch.Tensor,
        with_actor: tuple[bool, ...],
        bc_weight: float,
        bc_filter: BCFilter | None,
    ) -> dict[str, torch.Tensor]:
        """``len(with_actor)`` updates in one graph on a stacked batch ``[K, B, ...]``;
        each metric's values over the steps that have it."""
        use_bc = any(with_actor) and batch.guide_action is not None and bc_weight > 0.0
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
        with_actor: tuple[bool, ...],
        bc_weight: float,
        bc_filter: BCFilter | None,
    ) -> dict[str, torch.Tensor]:
        name = None if bc_filter is None else bc_filter.name
        kind = (with_actor, name, batch.x.shape, self.hyper.bf16, self.options)
        first = kind not in _SEEN
        if first:
            print(f"compiling the TD3 update ({_describe(with_actor, name)}) ...",
                  file=sys.stderr, flush=True)  # fmt: skip
        started = time.perf_counter()
        weight = torch.tensor(bc_weight, dtype=torch.float32)
        step = compiled_unit(self.options)
        metrics = step(state, batch, noise, weight, self.hyper, with_actor, bc_filter)
        if first:
            _SEEN.add(kind)
            seconds = time.perf_counter() - started
            self.compile_seconds += seconds
            print(f"compiled the TD3 update in {seconds:.1f} s", file=sys.stderr, flush=True)
        return metrics

    def warm_up(
        self, batch_size: int, bc_filter: BCFilter | None, guide_q: bool, units: bool = True
    ) -> None:
        """Compile now, on copies (the learner's weights, Adam state and RNG are untouched):
        with ``units`` the unit of ``policy_delay`` steps a round runs
        (``TD3Learner.update_stacked``), else the single steps ``TD3Learner.update`` runs;
        with ``bc_filter``'s BC term, or none."""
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
        delay = self.learner.cfg.policy_delay
        plans = [unit_plan(delay)] if units and delay <= MAX_UNIT else [(False,), (True,)]
        for plan in plans:
            k = len(plan)
            # Distinct tensors: inputs that alias one another would compile another graph.
            batch = TensorBatch(
                x=torch.zeros(k, batch_size, in_dim),
                action=torch.zeros(k, batch_size, act_dim),
                reward=torch.zeros(k, batch_size),
                next_x=torch.zeros(k, batch_size, in_dim),
                terminated=torch.zeros(k, batch_size),
                guide_action=None if bc_filter is None else torch.zeros(k, batch_size, act_dim),
                q_guide=torch.zeros(k, batch_size) if guide_q else None,
            )
            noise = torch.zeros(k, batch_size, act_dim)
            use_bc = bc_filter is not None and any(plan)
            self._run(scratch, batch, noise, plan, 1.0, bc_filter if use_bc else None)


def unit_plan(policy_delay: int) -> tuple[bool, ...]:
    """The steps of one unit: ``policy_delay`` critic steps, the actor's with the last."""
    return (False,) * (policy_delay - 1) + (True,)


def _describe(with_actor: tuple[bool, ...], bc_filter: str | None) -> str:
    if len(with_actor) > 1:
        what = f"{len(with_actor)} steps in one graph"
    else:
        what = "critics, actor and targets" if with_actor[0] else "critics"
    return what + ("" if bc_filter is None else f", BC filter '{bc_filter}'")


def _cloned(moments: tuple[Tensors, Tensors, Tensors]) -> tuple[Tensors, Tensors, Tensors]:
    exp_avg, exp_avg_sq, step = moments
    return [t.clone() for t in exp_avg], [t.clone() for t in exp_avg_sq], [t.clone() for t in step]
