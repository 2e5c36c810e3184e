"""stable-baselines3 TD3 + HerReplayBuffer at Shepherd's default settings: the peer."""

from __future__ import annotations

import gymnasium as gym
import numpy as np

import supervisor.estimators  # noqa: F401  (the built-in estimators' settings: a config needs them)
from agent.config import TrainConfig
from controllers.tasks import make_env


def make_sb3_td3(task: str, seed: int, cfg: TrainConfig | None = None, *, fused_adam: bool = False):
    """SB3's TD3 with the same networks, TD3 and HER settings and schedule as ``cfg``;
    ``fused_adam`` gives its optimisers the fused Adam Shepherd's use (one line for a user)."""
    # Imported here, not at the top: it is the optional `bench` extra, and the scripts that
    # use it still show their --help, and run their other configurations, without it.
    try:
        from stable_baselines3 import TD3, HerReplayBuffer
        from stable_baselines3.common.noise import NormalActionNoise
    except ImportError as exc:
        raise SystemExit(
            f"stable-baselines3 is not installed ({exc}): pip install -e '.[bench]'"
        ) from None

    cfg = cfg or TrainConfig.build({"task": task, "seed": seed})
    env = make_env(task)
    assert isinstance(env.action_space, gym.spaces.Box)
    act_dim = env.action_space.shape[0]
    sched, td3 = cfg.schedule, cfg.td3
    return TD3(
        "MultiInputPolicy",
        env,
        learning_rate=td3.actor_lr,
        buffer_size=cfg.replay.capacity,
        # SB3 trains once num_timesteps > learning_starts: one less makes it train after
        # the first round, as Shepherd does, so both run the same number of updates.
        learning_starts=max(0, sched.learning_starts - 1),
        batch_size=td3.batch_size,
        tau=td3.tau,
        gamma=td3.gamma,
        train_freq=(sched.train_every, "step"),
        gradient_steps=sched.gradient_steps,
        action_noise=NormalActionNoise(
            np.zeros(act_dim), cfg.exploration.noise_std * np.ones(act_dim)
        ),
        replay_buffer_class=HerReplayBuffer,
        replay_buffer_kwargs={
            "n_sampled_goal": cfg.replay.her_k,
            "goal_selection_strategy": "future",
        },
        policy_delay=td3.policy_delay,
        target_policy_noise=td3.target_noise,
        target_noise_clip=td3.target_noise_clip,
        policy_kwargs={
            "net_arch": list(td3.hidden),
            **({"optimizer_kwargs": {"fused": True}} if fused_adam else {}),
        },
        seed=seed,
        device="cpu",
        verbose=0,
    )
