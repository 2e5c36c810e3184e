"""TD3's networks, targets and optimisers, and the update that trains them.

``TD3Networks.update_stacked`` is the whole update in one place: it draws each step's
smoothing noise, decides which steps move the actor (TD3's policy delay), and runs
``agent.td3.unit_step`` on the learner's own tensors, eagerly or compiled
(``td3_update``). Both run the same function, so a checkpoint of either resumes with the
other.
"""

from __future__ import annotations

import copy

import torch

from agent.compiled_update import MAX_UNIT, CompiledUpdate
from agent.config import TD3Config
from agent.guidance import GuidanceMethod
from agent.networks import Actor, TwinCritic
from agent.td3 import (
    AdamMoments,
    AdamSettings,
    StepConstants,
    StepState,
    TensorBatch,
    actor_steps,
    bc_term,
    map_batch,
    smoothing_noise,
    unit_step,
)


def detached(module: torch.nn.Module) -> list[torch.Tensor]:
    return [p.detach() for p in module.parameters()]


class TD3Networks:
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
        # update rate over the foreach version. The update steps it through
        # ``agent.td3.adam_``; the optimisers hold its state, so checkpoints are theirs.
        self.actor_opt = torch.optim.Adam(self.actor.parameters(), lr=cfg.actor_lr, fused=True)
        self.critic_opt = torch.optim.Adam(self.critic.parameters(), lr=cfg.critic_lr, fused=True)
        self.updates = 0
        self.constants = StepConstants(
            gamma=cfg.gamma,
            tau=cfg.tau,
            target_noise_clip=cfg.target_noise_clip,
            action_l2=cfg.action_l2,
            bounds=target_bounds if cfg.clip_target else None,
            critic_adam=AdamSettings.of(self.critic_opt),
            actor_adam=AdamSettings.of(self.actor_opt),
            bf16=precision == "bf16",
        )
        self._state: StepState | None = None
        self.compiled: CompiledUpdate | None = None
        if update == "compiled":
            self.compiled = CompiledUpdate(self.constants, cfg.policy_delay)

    def step_state(self) -> StepState:
        """The learner's own tensors, as ``unit_step`` reads and writes them: its parameters
        without autograd, sharing their storage, and its optimisers' state. Kept from one
        unit to the next (parameters are loaded in place), and taken afresh after the
        optimisers' state is loaded (which replaces its tensors) or the learner copied."""
        if self._state is None:
            self._state = StepState(
                detached(self.actor),
                detached(self.critic),
                detached(self.actor_target),
                detached(self.critic_target),
                AdamMoments.of(self.actor_opt),
                AdamMoments.of(self.critic_opt),
            )
        return self._state

    def __getstate__(self) -> dict:
        # A copy (copy.deepcopy, pickle) has tensors of its own: its views are made anew.
        return {**self.__dict__, "_state": None}

    def warm_up(
        self,
        batch_size: int,
        guidance_method: GuidanceMethod | None,
        guide_q: bool,
        units: bool = True,
    ) -> None:
        """Compile the update's graphs now (nothing to do eagerly); the learner's weights,
        Adam state and RNG are untouched. ``units``: the units a round runs
        (``update_stacked``), else the single steps ``update`` runs."""
        if self.compiled is not None:
            self.compiled.warm_up(self.step_state(), batch_size, guidance_method, guide_q, units)

    def update(
        self,
        batch: TensorBatch,
        bc_weight: float = 0.0,
        guidance_method: GuidanceMethod | None = None,
    ) -> dict[str, torch.Tensor]:
        """One update (``update_stacked`` on one minibatch): the critics' gradient step;
        every ``policy_delay`` updates also the actor's (with the BC term where
        ``bc_weight > 0``) and a polyak step of both targets. Returns detached metrics."""
        stacked = map_batch(batch, lambda t: t.unsqueeze(0))
        values = self.update_stacked(stacked, bc_weight, guidance_method)
        return {name: value[0].reshape(()) for name, value in values.items()}

    def update_stacked(
        self,
        stacked: TensorBatch,
        bc_weight: float = 0.0,
        guidance_method: GuidanceMethod | None = None,
    ) -> dict[str, list[torch.Tensor]]:
        """The updates of a stacked batch's minibatches (``[n, B, ...]``) in order; each
        metric's values, one tensor per unit of steps, in the steps' order.

        Eagerly a unit is one step. Compiled, a unit is ``policy_delay`` steps in one
        graph where the counter is at a unit's start and the batch holds the whole unit,
        else one step; a unit's steps are the same updates either way."""
        delay, n, k = self.cfg.policy_delay, stacked.x.shape[0], 0
        values: dict[str, list[torch.Tensor]] = {}
        while k < n:
            size = 1
            if self.compiled is not None and delay <= MAX_UNIT and self.updates % delay == 0:
                size = delay if k + delay <= n else 1
            with_actor = tuple(bool(a) for a in actor_steps(self.updates, size, delay))
            part = map_batch(stacked, lambda t: t[k : k + size])  # noqa: B023
            noise = smoothing_noise(size, stacked.action.shape[1:], self.cfg.target_noise)
            term = bc_term(with_actor, part.guide_action, bc_weight, guidance_method)
            if self.compiled is not None:
                state = self.step_state()
                metrics = self.compiled.unit(state, part, noise, with_actor, bc_weight, term)
            else:
                metrics = unit_step(
                    self.step_state(), part, noise, bc_weight, self.constants, with_actor, term
                )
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
        self._state = None  # the optimisers' state tensors are new
        self.updates = int(state["updates"])
