"""A trained policy to take away: the actor and its normalisers in one file, and its loader.

``shepherd export RUN -o policy.pt`` writes the file; ``load_policy`` reads it back:

    from agent.export import load_policy

    policy = load_policy("policy.pt")
    obs, _ = env.reset(seed=0)                     # a gymnasium goal task (Dict observation)
    action = policy.env_action(obs["observation"], obs["desired_goal"])
    obs, reward, terminated, truncated, info = env.step(action)

This module imports nothing but torch, numpy and the standard library, so it can be
copied beside the file and used without Shepherd. The file is a plain dict (tensors,
ints, floats, strings, lists, dicts), read with ``torch.load(path, weights_only=True)``,
which unpickles no code:

    format         "shepherd-policy/1"
    task           the gymnasium env id the policy was trained on
    observation    {"keys": the observation's parts in input order ("observation",
                   and "desired_goal" for goal tasks), "obs_dim", "goal_dim"}
    action         {"low": [...], "high": [...]}: the task's action box
    hidden         the hidden layer widths (ReLU); the output layer has tanh
    normalizer     {"obs_mean", "obs_std", "goal_mean", "goal_std"}: tensors; "clip": float
    layers         [{"weight": [out, in], "bias": [out]}, ...]: ``torch.nn.Linear``'s layout
    trained        {"method", "seed", "env_steps", "policy_version"}: where it came from

The actor's input is ``concat(clip((obs - obs_mean) / obs_std, -clip, clip), the same
for the goal)``; its output, in ``[-1, 1]`` per dimension, maps linearly onto the
action box (``env_action``).

``save_onnx`` writes the same policy as an ONNX model with the normalisers folded in, for
onnxruntime (``agent.onnx_policy`` reads it); it needs the ``export`` extra (onnx and
onnxscript, which torch's exporter translates with).
"""

from __future__ import annotations

import contextlib
import itertools
import logging
import warnings
import zipfile
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import torch

FORMAT = "shepherd-policy/1"
_NORMALIZER_KEYS = ("obs_mean", "obs_std", "goal_mean", "goal_std")


class PolicyFileError(ValueError):
    """The file is not a Shepherd policy, or its parts do not fit together."""


@dataclass(frozen=True)
class Policy:
    """A deterministic actor: no exploration noise, no gradients, numpy in and out."""

    task: str
    weights: tuple[np.ndarray, ...]
    """``(W0, b0, W1, b1, ...)``, each ``W`` shaped ``[in, out]`` (float32)."""
    obs_mean: np.ndarray
    obs_std: np.ndarray
    goal_mean: np.ndarray
    goal_std: np.ndarray
    clip: float
    action_low: np.ndarray
    action_high: np.ndarray
    observation_keys: tuple[str, ...] = ("observation", "desired_goal")
    trained: dict[str, Any] = field(default_factory=dict)
    """Where the policy came from: method, seed, env steps, policy version."""

    @property
    def obs_dim(self) -> int:
        return len(self.obs_mean)

    @property
    def goal_dim(self) -> int:
        return len(self.goal_mean)

    @property
    def act_dim(self) -> int:
        return len(self.weights[-1])

    @property
    def hidden(self) -> tuple[int, ...]:
        return tuple(len(b) for b in self.weights[1:-2:2])

    def act(self, obs: np.ndarray, goal: np.ndarray) -> np.ndarray:
        """Actions in the policy's units, ``[-1, 1]`` per dimension (as guides give them).
        Batched (``obs [B, obs_dim]``, ``goal [B, goal_dim]`` to ``[B, act_dim]``) or one
        observation (``[obs_dim]``, ``[goal_dim]`` to ``[act_dim]``)."""
        obs_n = np.clip((obs - self.obs_mean) / self.obs_std, -self.clip, self.clip)
        goal_n = np.clip((goal - self.goal_mean) / self.goal_std, -self.clip, self.clip)
        h = np.concatenate([obs_n, goal_n], axis=-1, dtype=np.float32)
        layers = len(self.weights) // 2
        for i in range(layers):
            h = h @ self.weights[2 * i] + self.weights[2 * i + 1]
            if i < layers - 1:
                np.maximum(h, 0.0, out=h)
        return np.tanh(h)

    def env_action(self, obs: np.ndarray, goal: np.ndarray) -> np.ndarray:
        """``act``'s actions scaled onto the task's action box: what ``env.step`` takes."""
        unit = np.clip(self.act(obs, goal), -1.0, 1.0)
        low, high = self.action_low, self.action_high
        return (low + (unit + 1.0) * 0.5 * (high - low)).astype(np.float32)

    def to_document(self) -> dict[str, Any]:
        """The file's contents: plain types and tensors only."""
        tensor = torch.from_numpy
        pairs = zip(self.weights[::2], self.weights[1::2], strict=True)
        return {
            "format": FORMAT,
            "task": self.task,
            "observation": {
                "keys": list(self.observation_keys),
                "obs_dim": self.obs_dim,
                "goal_dim": self.goal_dim,
            },
            "action": {
                "low": [float(v) for v in self.action_low],
                "high": [float(v) for v in self.action_high],
            },
            "hidden": list(self.hidden),
            "normalizer": {
                **{k: tensor(np.array(getattr(self, k), np.float32)) for k in _NORMALIZER_KEYS},
                "clip": float(self.clip),
            },
            "layers": [
                {"weight": tensor(np.ascontiguousarray(w.T)), "bias": tensor(b.copy())}
                for w, b in pairs
            ],
            "trained": dict(self.trained),
        }

    @classmethod
    def from_document(cls, document: Any) -> Policy:
        """The policy a file's contents describe; ``PolicyFileError`` names what is wrong."""
        if not isinstance(document, dict) or document.get("format") != FORMAT:
            raise PolicyFileError(f"not a Shepherd policy file (format {FORMAT} expected)")
        try:
            norm = document["normalizer"]
            arrays = {k: _array(norm[k]) for k in _NORMALIZER_KEYS}
            weights: list[np.ndarray] = []
            for layer in document["layers"]:
                weights += [np.ascontiguousarray(_array(layer["weight"]).T), _array(layer["bias"])]
            policy = cls(
                task=str(document["task"]),
                weights=tuple(weights),
                clip=float(norm["clip"]),
                action_low=np.asarray(document["action"]["low"], np.float32),
                action_high=np.asarray(document["action"]["high"], np.float32),
                observation_keys=tuple(document["observation"]["keys"]),
                trained=dict(document.get("trained", {})),
                **arrays,
            )
        except (KeyError, TypeError, ValueError) as exc:
            raise PolicyFileError(f"policy file lacks or mangles {exc}") from None
        policy.check(document)
        return policy

    def check(self, document: dict[str, Any]) -> None:
        """The layers chain from the stated input to the action's width."""
        layout = document["observation"]
        widths = [layout["obs_dim"] + layout["goal_dim"], *document["hidden"], self.act_dim]
        shapes = [w.shape for w in self.weights[::2]]
        expected = list(itertools.pairwise(widths))
        if shapes != expected or len(self.obs_std) != self.obs_dim:
            raise PolicyFileError(f"policy file's layers {shapes} do not fit the widths {widths}")
        if self.action_low.shape != (self.act_dim,) or self.action_high.shape != (self.act_dim,):
            raise PolicyFileError(f"policy file's action box is not {self.act_dim} wide")


def _array(value: Any) -> np.ndarray:
    if not isinstance(value, torch.Tensor):
        raise TypeError(f"a tensor expected, got {type(value).__name__}")
    return value.detach().cpu().numpy().astype(np.float32)


def save_policy(policy: Policy, path: str | Path) -> Path:
    """Write ``policy`` to ``path`` (atomically: a temporary file, then a rename)."""
    path = Path(path)
    tmp = path.with_name(path.name + ".tmp")
    torch.save(policy.to_document(), tmp)
    tmp.replace(path)
    return path


def load_policy(path: str | Path) -> Policy:
    """The policy in a file ``shepherd export`` wrote; loads no code (``weights_only``)."""
    path = Path(path)
    if not path.is_file():
        raise PolicyFileError(f"policy file '{path}' does not exist")
    if not zipfile.is_zipfile(path):  # what torch.save writes
        raise PolicyFileError(f"'{path}' is not a policy file (shepherd export writes them)")
    try:
        document = torch.load(path, weights_only=True, map_location="cpu")
    except Exception as exc:  # torch raises a variety for files that are not its own
        first = (str(exc).strip().splitlines() or [type(exc).__name__])[0]
        raise PolicyFileError(f"cannot read policy file '{path}': {first}") from None
    return Policy.from_document(document)


class _FoldedActor(torch.nn.Module):
    """The policy as one graph, the normalisers folded in: the task's raw observation and
    goal in; ``act``'s actions and ``env_action``'s out. The same operations in the same
    order as ``Policy.act`` (``h @ W + b`` with ``W`` as ``[in, out]``), all in float32."""

    def __init__(self, policy: Policy) -> None:
        super().__init__()

        def constant(name: str, value: np.ndarray) -> None:
            self.register_buffer(name, torch.from_numpy(np.array(value, np.float32)))

        for key in _NORMALIZER_KEYS:
            constant(key, getattr(policy, key))
        constant("action_low", policy.action_low)
        constant("action_high", policy.action_high)
        for i, array in enumerate(policy.weights):
            constant(f"w{i}", array)
        self.layers = len(policy.weights) // 2
        self.clip = float(policy.clip)
        self.has_goal = policy.goal_dim > 0

    def forward(
        self, observation: torch.Tensor, goal: torch.Tensor | None = None
    ) -> tuple[torch.Tensor, torch.Tensor]:
        buffer = dict(self.named_buffers())
        obs_n = torch.clamp(
            (observation - buffer["obs_mean"]) / buffer["obs_std"], -self.clip, self.clip
        )
        parts = [obs_n]
        if self.has_goal:
            assert goal is not None
            scaled = (goal - buffer["goal_mean"]) / buffer["goal_std"]
            parts.append(torch.clamp(scaled, -self.clip, self.clip))
        h = torch.cat(parts, dim=-1)
        for i in range(self.layers):
            h = h @ buffer[f"w{2 * i}"] + buffer[f"w{2 * i + 1}"]
            if i < self.layers - 1:
                h = torch.relu(h)
        action = torch.tanh(h)
        low, high = buffer["action_low"], buffer["action_high"]
        env_action = low + (torch.clamp(action, -1.0, 1.0) + 1.0) * 0.5 * (high - low)
        return action, env_action


@contextlib.contextmanager
def _quiet_exporter() -> Iterator[None]:
    """Without the exporter's notes on what it skips (torchvision's operators, for one) and
    its deprecation warnings, none of which concern an MLP: a command prints one line."""
    logger = logging.getLogger("torch.onnx")
    level = logger.level
    logger.setLevel(logging.ERROR)
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            yield
    finally:
        logger.setLevel(level)


def save_onnx(policy: Policy, path: str | Path) -> Path:
    """Write ``policy`` to ``path`` as an ONNX model (``agent.onnx_policy`` documents its
    inputs, outputs and metadata), atomically. The batch size is free.

    Torch's default exporter (``torch.export``, translated to ONNX by onnxscript) is the one
    used: the TorchScript exporter it replaced is deprecated."""
    from agent.onnx_policy import ACTION, ENV_ACTION, GOAL, OBSERVATION, metadata

    path = Path(path)
    actor = _FoldedActor(policy).eval()
    # A batch of two: torch.export takes a dimension of size 1 for a constant.
    example = [torch.zeros(2, policy.obs_dim)]
    names = [OBSERVATION]
    if actor.has_goal:
        example.append(torch.zeros(2, policy.goal_dim))
        names.append(GOAL)
    batch = torch.export.Dim("batch")
    with _quiet_exporter():
        program = torch.onnx.export(
            actor,
            tuple(example),
            input_names=names,
            output_names=[ACTION, ENV_ACTION],
            dynamic_shapes={name: {0: batch} for name in names},
            dynamo=True,
            verbose=False,
            # ONNX's opset 18, which the translator writes natively: onnxruntime 1.14 on
            # runs it, older robot images included.
            opset_version=18,
        )
    assert program is not None  # the torch.export exporter returns the program
    program.model.metadata_props.update(
        metadata(
            policy.task,
            policy.observation_keys,
            policy.action_low,
            policy.action_high,
            policy.trained,
        )
    )
    tmp = path.with_name(path.name + ".tmp")
    program.save(tmp, external_data=False)
    tmp.replace(path)
    return path
