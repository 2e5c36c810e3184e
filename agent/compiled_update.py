"""``td3_update: compiled``: the TD3 update's ``unit_step`` (``agent.td3``) through
``torch.compile``, forward, backward, Adam and polyak in one graph per unit of steps.

The maths is ``agent.td3``'s, the same function the eager update runs; this module only
compiles it, once per process and kind of unit: a single step (critics only, or with the
actor), and ``policy_delay`` steps in one call (the critics' steps and the last one's
actor and polyak steps), which a round runs so that the per-call costs (dynamo's guards,
the wrapper's buffers and copies) are paid once per unit. Every BC filter's reference is
traced into the graphs. Adam is torch's fused kernel, the eager update's own call, run
between the graphs of a step (``agent.td3.adam_``: torch cannot trace it), so a unit is a
few graphs with Adam between them.

What is not in the graph: the smoothing noise is drawn eagerly (``smoothing_noise``), and
Q^G's values come in the batch, computed once per round. Rounding differs from the eager
update where inductor fuses and reorders, by about 1e-7 per step.
"""

from __future__ import annotations

import sys
import time
from collections.abc import Callable
from typing import Any

import torch

from agent.guidance import GuidanceMethod
from agent.td3 import AdamMoments, StepConstants, StepState, TensorBatch, unit_step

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
    (its steps, each method, each precision) is traced and compiled on its first call.
    Not ``fullgraph``: Adam runs between the graphs."""
    if options not in _COMPILED:
        # Variants: kinds of unit x the methods x network shapes x precisions; the default
        # limit (8) would silently fall back to eager for the later ones.
        dynamo_config: Any = torch._dynamo.config
        dynamo_config.recompile_limit = max(dynamo_config.recompile_limit, 64)
        _COMPILED[options] = torch.compile(
            unit_step, fullgraph=False, dynamic=False, options=dict(options) or None
        )
    return _COMPILED[options]


class CompiledUpdate:
    """Runs units of a learner's update through the compiled ``unit_step``."""

    def __init__(
        self,
        constants: StepConstants,
        policy_delay: int,
        options: tuple[tuple[str, Any], ...] = INDUCTOR_OPTIONS,
    ) -> None:
        """``options``: inductor's (for measuring them)."""
        self.hyper = constants
        self.policy_delay = policy_delay
        self.options = options
        self.compile_seconds = 0.0
        """Time spent compiling so far in this learner (0 where the graphs were compiled
        for another learner of the same shapes in this process)."""

    def unit(
        self,
        state: StepState,
        batch: TensorBatch,
        noise: torch.Tensor,
        with_actor: tuple[bool, ...],
        bc_weight: float,
        guidance_method: GuidanceMethod | None,
    ) -> dict[str, torch.Tensor]:
        """``unit_step`` compiled: ``len(with_actor)`` updates in one graph on a stacked
        batch ``[K, B, ...]``; ``guidance_method`` None leaves the BC term out."""
        name = None if guidance_method is None else guidance_method.name
        kind = (with_actor, name, batch.x.shape, self.hyper.bf16, self.options)
        first = kind not in _SEEN
        if first:
            what = _describe(with_actor, name)
            print(f"compiling the TD3 update ({what}) ...", file=sys.stderr, flush=True)
        started = time.perf_counter()
        # A tensor, not a float: linear's weight changes every round, and a float would be
        # a constant of the graph, compiled anew for each value.
        weight = torch.tensor(bc_weight, dtype=torch.float32)
        step = compiled_unit(self.options)
        metrics = step(state, batch, noise, weight, self.hyper, with_actor, guidance_method)
        if first:
            _SEEN.add(kind)
            seconds = time.perf_counter() - started
            self.compile_seconds += seconds
            print(f"compiled the TD3 update in {seconds:.1f} s", file=sys.stderr, flush=True)
        return metrics

    def warm_up(
        self,
        state: StepState,
        batch_size: int,
        guidance_method: GuidanceMethod | None,
        guide_q: bool,
        units: bool = True,
    ) -> None:
        """Compile now, on copies of ``state`` (the learner's weights, Adam state and RNG
        are untouched): with ``units`` the unit of ``policy_delay`` steps a round runs,
        else the single steps; with ``guidance_method``'s BC term, or none."""
        scratch = StepState(
            actor=[t.clone() for t in state.actor],
            critic=[t.clone() for t in state.critic],
            actor_target=[t.clone() for t in state.actor_target],
            critic_target=[t.clone() for t in state.critic_target],
            actor_moments=_cloned(state.actor_moments),
            critic_moments=_cloned(state.critic_moments),
        )
        in_dim = state.actor[0].shape[1]
        act_dim = state.actor[-1].shape[0]
        delay = self.policy_delay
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
                guide_action=None
                if guidance_method is None
                else torch.zeros(k, batch_size, act_dim),
                q_guide=torch.zeros(k, batch_size) if guide_q else None,
            )
            noise = torch.zeros(k, batch_size, act_dim)
            use_bc = guidance_method is not None and any(plan)
            self.unit(scratch, batch, noise, plan, 1.0, guidance_method if use_bc else None)


def unit_plan(policy_delay: int) -> tuple[bool, ...]:
    """The steps of one unit: ``policy_delay`` critic steps, the actor's with the last."""
    return (False,) * (policy_delay - 1) + (True,)


def _describe(with_actor: tuple[bool, ...], guidance_method: str | None) -> str:
    if len(with_actor) > 1:
        what = f"{len(with_actor)} steps in one graph"
    else:
        what = "critics, actor and targets" if with_actor[0] else "critics"
    return what + ("" if guidance_method is None else f", method '{guidance_method}'")


def _cloned(moments: AdamMoments) -> AdamMoments:
    return AdamMoments(
        [t.clone() for t in moments.exp_avg],
        [t.clone() for t in moments.exp_avg_sq],
        [t.clone() for t in moments.step],
    )
