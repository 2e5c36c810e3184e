"""A trained policy as an ONNX model, and its reader: what a robot's computer runs.

``shepherd export RUN --format onnx -o policy.onnx`` writes the model
(``agent.export.save_onnx``); ``load_onnx_policy`` reads it back and runs it with
onnxruntime:

    from agent.onnx_policy import load_onnx_policy

    policy = load_onnx_policy("policy.onnx")
    action = policy.env_action(obs["observation"], obs["desired_goal"])  # for env.step

This module imports nothing but numpy, onnxruntime and the standard library, so it can be
copied beside the file and used without Shepherd or torch. Without it, onnxruntime alone:

    import onnxruntime

    session = onnxruntime.InferenceSession("policy.onnx")
    action, env_action = session.run(None, {"observation": obs_batch, "goal": goal_batch})

The model's normalisers are folded in: it takes the task's raw arrays, float32, batched.

    inputs         "observation" [B, obs_dim], and for goal tasks "goal" [B, goal_dim]
                   (the desired goal)
    outputs        "action" [B, act_dim]: the actor's output in [-1, 1], what the run's
                   policy acts (``agent.export.Policy.act``); "env_action": the same
                   scaled onto the task's action box, what ``env.step`` takes
    metadata       the model's metadata_props: "format" (``FORMAT``), "task", and as JSON
                   "observation_keys", "action_low", "action_high" and "trained" (method,
                   seed, env steps, policy version)
"""

from __future__ import annotations

import json
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

FORMAT = "shepherd-policy-onnx/1"
OBSERVATION, GOAL = "observation", "goal"
ACTION, ENV_ACTION = "action", "env_action"


class OnnxPolicyError(ValueError):
    """The file is not a Shepherd ONNX policy, or onnxruntime cannot run it."""


def metadata(
    task: str,
    observation_keys: tuple[str, ...],
    action_low: np.ndarray,
    action_high: np.ndarray,
    trained: dict[str, Any],
) -> dict[str, str]:
    """The model's metadata_props: what ``load_onnx_policy`` reads back beside the graph."""
    return {
        "format": FORMAT,
        "task": task,
        "observation_keys": json.dumps(list(observation_keys)),
        "action_low": json.dumps([float(v) for v in action_low]),
        "action_high": json.dumps([float(v) for v in action_high]),
        "trained": json.dumps(trained),
    }


@dataclass(frozen=True)
class OnnxPolicy:
    """The exported actor under onnxruntime: deterministic, numpy in and out. It has the
    ``act`` of guides and of ``agent.export.Policy``, so the episode loop runs it as it
    runs them."""

    task: str
    session: Any
    """The ``onnxruntime.InferenceSession`` of the model."""
    action_low: np.ndarray
    action_high: np.ndarray
    has_goal: bool
    """Whether the model takes a goal (a goal task's policy)."""
    observation_keys: tuple[str, ...] = ("observation", "desired_goal")
    trained: dict[str, Any] = field(default_factory=dict)
    """Where the policy came from: method, seed, env steps, policy version."""

    @property
    def version(self) -> int:
        """The learner's policy version it was exported at (episodes record it)."""
        return int(self.trained.get("policy_version", 0))

    def act(self, obs: np.ndarray, goal: np.ndarray | None = None) -> np.ndarray:
        """Actions in ``[-1, 1]`` per dimension, batched (``[B, obs_dim]``, ``[B, goal_dim]``
        to ``[B, act_dim]``) or for one observation (``[obs_dim]`` to ``[act_dim]``); the
        goal is ignored by a policy of a task without goals."""
        return self._run(ACTION, obs, goal)

    def env_action(self, obs: np.ndarray, goal: np.ndarray | None = None) -> np.ndarray:
        """``act``'s actions scaled onto the task's action box: what ``env.step`` takes."""
        return self._run(ENV_ACTION, obs, goal)

    def _run(self, output: str, obs: np.ndarray, goal: np.ndarray | None) -> np.ndarray:
        single = np.ndim(obs) == 1
        feed = {OBSERVATION: np.atleast_2d(np.asarray(obs, np.float32))}
        if self.has_goal:
            if goal is None:
                raise ValueError(f"the policy of {self.task} acts on a goal too")
            feed[GOAL] = np.atleast_2d(np.asarray(goal, np.float32))
        (result,) = self.session.run([output], feed)
        return result[0] if single else result


def load_onnx_policy(path: str | Path, threads: int = 1) -> OnnxPolicy:
    """The policy in an ONNX file ``shepherd export --format onnx`` wrote, on onnxruntime's
    CPU provider. One thread by default: a 400-300 MLP on a batch of one is faster without
    a thread pool's hand-offs, and leaves the robot's other cores alone."""
    import onnxruntime

    path = Path(path)
    if not path.is_file():
        raise OnnxPolicyError(f"policy file '{path}' does not exist")
    options = onnxruntime.SessionOptions()
    options.intra_op_num_threads = threads
    options.inter_op_num_threads = threads
    try:
        session = onnxruntime.InferenceSession(
            str(path), options, providers=["CPUExecutionProvider"]
        )
    except Exception as exc:  # onnxruntime raises its own kinds for files it cannot read
        first = (str(exc).strip().splitlines() or [type(exc).__name__])[0]
        raise OnnxPolicyError(f"cannot read ONNX policy '{path}': {first}") from None
    props = session.get_modelmeta().custom_metadata_map
    if props.get("format") != FORMAT:
        raise OnnxPolicyError(
            f"'{path}' is an ONNX model but not a Shepherd policy (format {FORMAT} expected)"
        )
    try:
        return OnnxPolicy(
            task=props["task"],
            session=session,
            action_low=np.asarray(json.loads(props["action_low"]), np.float32),
            action_high=np.asarray(json.loads(props["action_high"]), np.float32),
            has_goal=any(i.name == GOAL for i in session.get_inputs()),
            observation_keys=tuple(json.loads(props["observation_keys"])),
            trained=dict(json.loads(props["trained"])),
        )
    except (KeyError, TypeError, ValueError) as exc:
        raise OnnxPolicyError(f"ONNX policy '{path}' lacks or mangles its metadata {exc}") from None
