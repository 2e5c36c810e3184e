"""``shepherd export``: a run's trained actor as a policy file (``agent.export``; with
``--format onnx`` an ONNX model, ``agent.onnx_policy``), and the one place that reads a
policy from a run directory or a policy file for ``eval`` and ``render``."""

from __future__ import annotations

import argparse
import importlib.util
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any

from agent.config import ConfigError

if TYPE_CHECKING:
    from agent.config import TrainConfig
    from agent.export import Policy
    from agent.onnx_policy import OnnxPolicy
    from agent.policy import PolicySnapshot, VersionedActor

ONNX_SUFFIX = ".onnx"
"""How ``eval`` and ``render`` tell an ONNX policy file from a ``.pt`` one."""
EXPORT_EXTRA = "pip install 'shepherd[export]'"


@dataclass(frozen=True)
class LoadedPolicy:
    """A policy and, where it came from a run directory, that run."""

    policy: Policy | OnnxPolicy
    """The actor and its normalisers in numpy, or an ONNX file's model under onnxruntime."""
    run_dir: Path | None = None
    config: TrainConfig | None = None
    """The run's resolved config (its supervisor and test set); None for a policy file."""

    def describe(self) -> str:
        from agent.onnx_policy import OnnxPolicy

        kind = "ONNX policy file" if isinstance(self.policy, OnnxPolicy) else "policy file"
        source = f"run {self.run_dir}" if self.run_dir is not None else kind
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


def missing_modules(*names: str) -> list[str]:
    """Which of these modules this Python cannot import (an extra not installed)."""
    return [name for name in names if importlib.util.find_spec(name) is None]


def load_onnx(path: Path) -> LoadedPolicy:
    """An ONNX policy file, on onnxruntime."""
    if missing_modules("onnxruntime"):
        raise ConfigError(
            f"'{path}': running an ONNX policy needs onnxruntime: {EXPORT_EXTRA} "
            "(or pip install onnxruntime)"
        )
    from agent.onnx_policy import OnnxPolicyError, load_onnx_policy

    try:
        return LoadedPolicy(load_onnx_policy(path))
    except OnnxPolicyError as exc:
        raise ConfigError(str(exc)) from None


def load_source(source: str, task: str | None = None) -> LoadedPolicy:
    """A run directory or a policy file (``.pt``, or ONNX by its ``.onnx`` name); ``task``
    must agree with what it was trained on."""
    from agent.export import PolicyFileError, load_policy

    path = Path(source)
    if path.is_dir():
        loaded = policy_of_run(path)
    elif path.suffix == ONNX_SUFFIX:
        loaded = load_onnx(path)
    else:
        try:
            loaded = LoadedPolicy(load_policy(path))
        except PolicyFileError as exc:
            raise ConfigError(str(exc)) from None
    if task is not None and task != loaded.policy.task:
        raise ConfigError(f"--task {task}: the policy was trained on {loaded.policy.task}")
    return loaded


def actor_of(loaded: LoadedPolicy) -> VersionedActor:
    """What the episode loop runs for the loaded policy: the numpy snapshot of a run's or a
    ``.pt`` file's actor, or an ONNX file's model itself (run with onnxruntime, so that
    ``eval`` scores the file a robot runs, not a copy of its weights)."""
    from agent.export import Policy

    return snapshot_of(loaded.policy) if isinstance(loaded.policy, Policy) else loaded.policy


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


def _output(args: argparse.Namespace) -> tuple[str, Path]:
    """The format and the file to write: ``--format``, else by ``-o``'s name; an ONNX file's
    name ends in ``.onnx``, and only an ONNX file's does, since ``eval`` goes by it."""
    named = None if args.output is None else Path(args.output)
    fmt = args.format or ("onnx" if named is not None and named.suffix == ONNX_SUFFIX else "pt")
    out = named or Path("policy" + (ONNX_SUFFIX if fmt == "onnx" else ".pt"))
    if (fmt == "onnx") != (out.suffix == ONNX_SUFFIX):
        rule = (
            "an ONNX policy file's name must end in" if fmt == "onnx" else "only ONNX files end in"
        )
        raise ConfigError(
            f"-o {out}: {rule} {ONNX_SUFFIX} (shepherd eval reads the format from it)"
        )
    if out.is_dir():
        raise ConfigError(f"-o {out}: is a directory; name the file to write")
    if fmt == "onnx":
        missing = missing_modules("onnx", "onnxscript", "onnxruntime")
        if missing:
            raise ConfigError(
                f"--format onnx needs the export extra ({', '.join(missing)} missing): "
                f"{EXPORT_EXTRA}"
            )
    return fmt, out


def onnx_difference(policy: Policy, path: Path, count: int = 1000) -> float:
    """The largest difference between the ONNX file's actions under onnxruntime and the
    policy's own, on ``count`` inputs drawn around the normalisers' means (within two of
    their standard deviations, and past the clip for a few)."""
    import numpy as np

    from agent.onnx_policy import load_onnx_policy

    rng = np.random.default_rng(0)
    obs = policy.obs_mean + policy.obs_std * rng.normal(0.0, 2.0, (count, policy.obs_dim))
    goal = policy.goal_mean + policy.goal_std * rng.normal(0.0, 2.0, (count, policy.goal_dim))
    obs, goal = obs.astype(np.float32), goal.astype(np.float32)
    actions = load_onnx_policy(path).act(obs, goal)
    return float(np.abs(actions - policy.act(obs, goal)).max())


def cmd_export(args: argparse.Namespace) -> int:
    from agent.export import Policy, save_onnx, save_policy

    fmt, out = _output(args)
    loaded = policy_of_run(Path(args.run_dir))
    p = loaded.policy
    assert isinstance(p, Policy)  # a run's actor is read into numpy, never into onnxruntime
    out.parent.mkdir(parents=True, exist_ok=True)
    what = (
        f"the actor of {loaded.describe()} on {p.task} "
        f"(input {p.obs_dim}+{p.goal_dim}, hidden {list(p.hidden)}, {p.act_dim} actions)"
    )
    if fmt == "onnx":
        save_onnx(p, out)
        difference = onnx_difference(p, out)
        print(
            f"wrote {out}: {what} as ONNX, its normalisers folded in; onnxruntime's actions "
            f"differ from the policy's by at most {difference:.1e}; load it with "
            "agent.onnx_policy.load_onnx_policy or onnxruntime"
        )
    else:
        save_policy(p, out)
        print(f"wrote {out}: {what}; load it with agent.export.load_policy")
    return 0


def add_commands(sub: Any) -> None:
    export = sub.add_parser(
        "export", help="write a run's trained actor and normalisers as a policy file"
    )
    export.add_argument("run_dir", metavar="RUN_DIR", help="a run directory with a checkpoint")
    export.add_argument(
        "-o", "--output", help="file to write (default policy.pt, with --format onnx policy.onnx)"
    )
    export.add_argument(
        "--format",
        choices=("pt", "onnx"),
        help="pt: the actor and normalisers as tensors, for agent.export.load_policy (torch); "
        "onnx: one ONNX model, normalisers folded in, for onnxruntime (needs the export "
        "extra). Default: onnx where -o ends in .onnx, else pt",
    )
    export.set_defaults(func=cmd_export)
