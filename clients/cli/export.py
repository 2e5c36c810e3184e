"""``shepherd export``: a run's trained actor as a policy file (``agent.export``), and the
one place that reads a policy from a run directory or a policy file for ``eval`` and
``render``."""

from __future__ import annotations

import argparse
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any

from agent.config import ConfigError

if TYPE_CHECKING:
    from agent.config import TrainConfig
    from agent.export import Policy
    from agent.policy import PolicySnapshot


@dataclass(frozen=True)
class LoadedPolicy:
    """A policy and, where it came from a run directory, that run."""

    policy: Policy
    run_dir: Path | None = None
    config: TrainConfig | None = None
    """The run's resolved config (its supervisor and test set); None for a policy file."""

    def describe(self) -> str:
        source = f"run {self.run_dir}" if self.run_dir is not None else "policy file"
        trained = self.policy.trained
        steps = trained.get("env_steps")
        return f"{source}, method '{trained.get('method')}', {steps} env steps"


def policy_of_run(run_dir: Path) -> LoadedPolicy:
    """The actor of the run's last checkpoint with its normalisers, as ``Policy``."""
    import gymnasium as gym
    import numpy as np

    from agent.export import Policy
    from agent.networks import Actor
    from agent.normalizer import Normalizer
    from agent.run_dir import RunDirectory, RunDirError
    from controllers.tasks import GymTask

    run = RunDirectory.open(run_dir)
    cfg = run.load_config()
    state = run.load_checkpoint()
    if state is None:
        raise RunDirError(f"'{run_dir}' has no checkpoint yet; nothing trained to export")
    learner = state["learner"]
    rc = cfg.replay
    obs_norm = Normalizer(len(learner["obs_norm"]["sum"]), rc.normalizer_eps, rc.normalizer_clip)
    goal_norm = Normalizer(len(learner["goal_norm"]["sum"]), rc.normalizer_eps, rc.normalizer_clip)
    obs_norm.load_state_dict(learner["obs_norm"])
    goal_norm.load_state_dict(learner["goal_norm"])
    actor_state = learner["td3"]["actor"]
    act_dim = len(actor_state[f"layers.{len(cfg.td3.hidden)}.bias"])
    actor = Actor(obs_norm.size + goal_norm.size, act_dim, cfg.td3.hidden)
    try:
        actor.load_state_dict(actor_state)
    except RuntimeError as exc:
        raise RunDirError(f"checkpoint in '{run_dir}' does not fit its config: {exc}") from None
    space = GymTask(cfg.task).env.action_space
    assert isinstance(space, gym.spaces.Box)  # GymTask refuses any other
    policy = Policy(
        task=cfg.task,
        # The snapshot's own conversion, so that the policy acts exactly as the run's
        # evaluation did (the same arrays, the same float32 arithmetic).
        weights=actor.numpy_weights(),
        obs_mean=obs_norm.mean.copy(),
        obs_std=obs_norm.std.copy(),
        goal_mean=goal_norm.mean.copy(),
        goal_std=goal_norm.std.copy(),
        clip=obs_norm.clip,
        action_low=np.asarray(space.low, np.float32).ravel(),
        action_high=np.asarray(space.high, np.float32).ravel(),
        observation_keys=("observation", "desired_goal") if goal_norm.size else ("observation",),
        trained={
            "method": cfg.method,
            "seed": cfg.seed,
            "env_steps": int(state["counters"]["env_steps"]),
            "policy_version": int(learner["version"]),
        },
    )
    return LoadedPolicy(policy, Path(run_dir), cfg)


def load_source(source: str, task: str | None = None) -> LoadedPolicy:
    """A run directory or a policy file; ``task`` must agree with what it was trained on."""
    from agent.export import PolicyFileError, load_policy

    path = Path(source)
    if path.is_dir():
        loaded = policy_of_run(path)
    else:
        try:
            loaded = LoadedPolicy(load_policy(path))
        except PolicyFileError as exc:
            raise ConfigError(str(exc)) from None
    if task is not None and task != loaded.policy.task:
        raise ConfigError(f"--task {task}: the policy was trained on {loaded.policy.task}")
    return loaded


def snapshot_of(policy: Policy) -> PolicySnapshot:
    """The policy as the episode loop and the collectors take it."""
    from agent.policy import PolicySnapshot

    return PolicySnapshot(
        version=int(policy.trained.get("policy_version", 0)),
        weights=policy.weights,
        obs_mean=policy.obs_mean,
        obs_std=policy.obs_std,
        goal_mean=policy.goal_mean,
        goal_std=policy.goal_std,
        clip=policy.clip,
    )


def cmd_export(args: argparse.Namespace) -> int:
    from agent.export import save_policy

    loaded = policy_of_run(Path(args.run_dir))
    out = Path(args.output)
    if out.is_dir():
        raise ConfigError(f"-o {out}: is a directory; name the file to write")
    out.parent.mkdir(parents=True, exist_ok=True)
    save_policy(loaded.policy, out)
    p = loaded.policy
    print(
        f"wrote {out}: the actor of {loaded.describe()} on {p.task} "
        f"(input {p.obs_dim}+{p.goal_dim}, hidden {list(p.hidden)}, {p.act_dim} actions); "
        f"load it with agent.export.load_policy"
    )
    return 0


def add_commands(sub: Any) -> None:
    export = sub.add_parser(
        "export", help="write a run's trained actor and normalisers as a policy file"
    )
    export.add_argument("run_dir", metavar="RUN_DIR", help="a run directory with a checkpoint")
    export.add_argument("-o", "--output", default="policy.pt", help="file to write")
    export.set_defaults(func=cmd_export)
