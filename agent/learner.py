"""The learner: TD3 networks, normalisers and the HER buffer, trained from whole episodes."""

from __future__ import annotations

import numpy as np
import torch

from agent.config import TrainConfig
from agent.episode import Episode
from agent.guidance import method_of
from agent.guide_q import GuideQ
from agent.normalizer import Normalizer
from agent.policy import PolicySnapshot
from agent.replay import Batch, HerReplayBuffer
from agent.td3 import TensorBatch, actor_steps, return_bounds
from agent.td3_networks import TD3Networks
from controllers.protocols import Actor, TaskShape


class Learner:
    """Consumes episodes, trains in rounds, and publishes its actor as a snapshot."""

    def __init__(
        self,
        cfg: TrainConfig,
        task: TaskShape,
        guide: Actor | None = None,
        guide_q: GuideQ | None = None,
    ) -> None:
        self.guidance_method = method_of(cfg.method)
        if self.guidance_method.needs_guide and guide is None:
            raise ValueError(f"method '{cfg.method}' needs a guide")
        if cfg.uses_guide_q and guide_q is None:
            raise ValueError(f"method '{cfg.method}' with these settings needs Q^G")
        # Batches carry Q^G's values only for a filter that compares against them.
        self.guide_q = guide_q if self.guidance_method.needs_guide_q else None
        self.cfg = cfg
        self.task = task
        self.guide = guide if self.guidance_method.needs_guide else None
        torch.set_flush_denormal(True)  # denormal Adam state slows CPU matmuls severalfold
        torch.manual_seed(cfg.seed)
        self.rng = np.random.default_rng(np.random.SeedSequence([cfg.seed, 0x5EED]))
        bounds = return_bounds(task.reward_range, cfg.td3.gamma)
        self.td3 = TD3Networks(
            cfg.td3,
            task.obs_dim + task.goal_dim,
            task.act_dim,
            bounds,
            cfg.td3_update,
            cfg.td3_precision,
        )
        rc = cfg.replay
        self.obs_norm = Normalizer(task.obs_dim, rc.normalizer_eps, rc.normalizer_clip)
        self.goal_norm = Normalizer(task.goal_dim, rc.normalizer_eps, rc.normalizer_clip)
        self.buffer = HerReplayBuffer(
            rc.capacity, task.obs_dim, task.goal_dim, task.act_dim, task.reward_fn, rc.her_k
        )
        self.version = 0
        if cfg.init_critic_from_qg and guide_q is not None:
            # Q^pi_0 <- Q^G (paper, Eq. 5): critics, their targets and the input scaling.
            self.td3.critic.load_state_dict(guide_q.critic.state_dict())
            self.td3.critic_target.load_state_dict(guide_q.critic.state_dict())
            self.obs_norm.load_state_dict(guide_q.obs_norm.state_dict())
            self.goal_norm.load_state_dict(guide_q.goal_norm.state_dict())
        if self.td3.compiled is not None:
            # Compile now, once per process, rather than inside the first round's timing.
            uses_bc = self.guide is not None and self.guidance_method.bc_weight(cfg.guidance, 0) > 0
            self.td3.warm_up(
                cfg.td3.batch_size,
                self.guidance_method if uses_bc else None,
                self.guide_q is not None,
            )

    def add_episodes(self, episodes: list[Episode]) -> None:
        for episode in episodes:
            self.buffer.add(episode)
            self.obs_norm.update(episode.obs)
            # Relabelled goals are achieved goals, so both kinds shape the goal statistics.
            self.goal_norm.update(episode.desired_goal)
            self.goal_norm.update(episode.achieved_goal)

    def to_tensors(self, batch: Batch, actor_steps: np.ndarray | None = None) -> TensorBatch:
        """Normalise and concatenate a (possibly stacked) batch into network inputs; with a
        guide, add its action for every sample under the sample's (relabelled) goal.

        ``actor_steps`` (``[n]`` bools, for a stacked batch of ``n`` minibatches) names the
        minibatches whose update has an actor step. The guide's actions and Q^G's values
        are read in the actor step only (the BC term is the actor's), so they are computed
        for those alone and left zero elsewhere: with TD3's policy delay of 2, half the
        round's guide actions and Q^G passes, for the same updates.
        """
        obs = self.obs_norm.normalize(batch.obs)
        goal = self.goal_norm.normalize(batch.goal)
        next_obs = self.obs_norm.normalize(batch.next_obs)
        guide_action = q_guide = None
        if self.guide is not None:
            chosen = slice(None) if actor_steps is None else actor_steps
            s, g = batch.obs[chosen], batch.goal[chosen]
            flat = self.guide.act(s.reshape(-1, s.shape[-1]), g.reshape(-1, g.shape[-1]))
            actions = np.zeros(batch.action.shape, np.float32)
            actions[chosen] = np.asarray(flat, np.float32).reshape(*s.shape[:-1], -1)
            guide_action = torch.from_numpy(actions)
            if self.guide_q is not None:
                q_guide = torch.zeros(batch.action.shape[:-1])
                q_guide[chosen] = self.guide_q.q(s, g, actions[chosen])
        return TensorBatch(
            x=torch.from_numpy(np.concatenate([obs, goal], axis=-1)),
            action=torch.from_numpy(batch.action),
            reward=torch.from_numpy(batch.reward),
            next_x=torch.from_numpy(np.concatenate([next_obs, goal], axis=-1)),
            terminated=torch.from_numpy(batch.terminated),
            guide_action=guide_action,
            q_guide=q_guide,
        )

    def train(self, gradient_steps: int, env_steps: int = 0) -> dict[str, float]:
        """Run ``gradient_steps`` TD3 updates; return the round's mean of each metric."""
        if gradient_steps == 0:
            return {}
        weight = self.guidance_method.bc_weight(self.cfg.guidance, env_steps)
        # Which of the round's updates step the actor too (TD3's counter, as it will run).
        with_actor = actor_steps(self.td3.updates, gradient_steps, self.cfg.td3.policy_delay)
        stacked = self.to_tensors(
            self.buffer.sample(self.cfg.td3.batch_size, self.rng, n_batches=gradient_steps),
            with_actor,
        )
        sums = self.td3.update_stacked(stacked, weight, self.guidance_method)
        self.version += 1
        # One value per unit of steps (a step eagerly), in the steps' order.
        metrics = {
            name: float(torch.cat([v.reshape(-1) for v in values]).mean())
            for name, values in sums.items()
        }
        if self.guide is not None:
            metrics["bc_weight"] = weight
        return metrics

    def snapshot(self) -> PolicySnapshot:
        return PolicySnapshot(
            version=self.version,
            weights=self.td3.actor.numpy_weights(),
            obs_mean=self.obs_norm.mean.copy(),
            obs_std=self.obs_norm.std.copy(),
            goal_mean=self.goal_norm.mean.copy(),
            goal_std=self.goal_norm.std.copy(),
            clip=self.obs_norm.clip,
        )

    def state_dict(self) -> dict:
        """Everything that determines what the learner does next, RNG states included."""
        return {
            "td3": self.td3.state_dict(),
            "obs_norm": self.obs_norm.state_dict(),
            "goal_norm": self.goal_norm.state_dict(),
            "buffer": self.buffer.state_dict(),
            "rng": self.rng.bit_generator.state,
            "torch_rng": torch.get_rng_state(),
            "version": self.version,
        }

    def load_state_dict(self, state: dict) -> None:
        self.td3.load_state_dict(state["td3"])
        self.obs_norm.load_state_dict(state["obs_norm"])
        self.goal_norm.load_state_dict(state["goal_norm"])
        self.buffer.load_state_dict(state["buffer"])
        self.rng.bit_generator.state = state["rng"]
        torch.set_rng_state(state["torch_rng"])
        self.version = int(state["version"])
