"""The ONNX export (``agent.export.save_onnx``) read back by ``agent.onnx_policy`` under
onnxruntime: the same actions as ``Policy.act``, any batch size, the metadata kept, with
and without a goal. Policies built by hand here; a trained run's is in
tests/clients/test_export_eval.py."""

from __future__ import annotations

import itertools
from pathlib import Path

import numpy as np
import onnx
import onnxruntime
import pytest
from onnx import TensorProto, helper

from agent.export import Policy, save_onnx
from agent.onnx_policy import (
    ACTION,
    ENV_ACTION,
    GOAL,
    OBSERVATION,
    OnnxPolicyError,
    load_onnx_policy,
)


def random_policy(obs_dim: int, goal_dim: int, hidden: tuple[int, ...], seed: int) -> Policy:
    rng = np.random.default_rng(seed)
    widths = [obs_dim + goal_dim, *hidden, 3]
    weights: list[np.ndarray] = []
    for fan_in, fan_out in itertools.pairwise(widths):
        weights += [
            rng.normal(0, 1 / np.sqrt(fan_in), (fan_in, fan_out)),
            rng.normal(0, 0.1, fan_out),
        ]

    def f32(a: np.ndarray) -> np.ndarray:
        return np.asarray(a, np.float32)

    return Policy(
        task="Toy-v0",
        weights=tuple(f32(w) for w in weights),
        obs_mean=f32(rng.normal(0, 1, obs_dim)),
        obs_std=f32(rng.uniform(0.01, 2.0, obs_dim)),
        goal_mean=f32(rng.normal(0, 1, goal_dim)),
        goal_std=f32(rng.uniform(0.01, 2.0, goal_dim)),
        clip=5.0,
        action_low=f32([-1.0, -2.0, 0.0]),
        action_high=f32([1.0, 2.0, 0.5]),
        observation_keys=("observation", "desired_goal") if goal_dim else ("observation",),
        trained={"method": "none", "seed": seed, "env_steps": 1000, "policy_version": 7},
    )


def inputs(policy: Policy, count: int) -> tuple[np.ndarray, np.ndarray]:
    """Raw inputs around the normalisers' means, some past the clip (3 std, clip 5)."""
    rng = np.random.default_rng(1)
    obs = policy.obs_mean + policy.obs_std * rng.normal(0, 3, (count, policy.obs_dim))
    goal = policy.goal_mean + policy.goal_std * rng.normal(0, 3, (count, policy.goal_dim))
    return obs.astype(np.float32), goal.astype(np.float32)


@pytest.mark.parametrize("goal_dim", [3, 0], ids=["goal task", "no goal"])
def test_onnx_policy_acts_as_the_policy(tmp_path: Path, goal_dim: int) -> None:
    policy = random_policy(7, goal_dim, (16, 8), seed=goal_dim)
    path = save_onnx(policy, tmp_path / "policy.onnx")
    onnx = load_onnx_policy(path)
    assert (onnx.task, onnx.trained, onnx.version) == ("Toy-v0", policy.trained, 7)
    assert onnx.observation_keys == policy.observation_keys and onnx.has_goal == bool(goal_dim)
    np.testing.assert_array_equal(onnx.action_low, policy.action_low)
    for count in (1, 5, 300):  # the batch size is free
        obs, goal = inputs(policy, count)
        actions = onnx.act(obs, goal)
        assert actions.shape == (count, 3) and actions.dtype == np.float32
        np.testing.assert_allclose(actions, policy.act(obs, goal), atol=1e-5, rtol=0)
        np.testing.assert_allclose(
            onnx.env_action(obs, goal), policy.env_action(obs, goal), atol=1e-5, rtol=0
        )
    obs, goal = inputs(policy, 300)
    assert np.ptp(policy.act(obs, goal), axis=0).min() > 0.1  # not a constant policy
    np.testing.assert_allclose(onnx.act(obs[0], goal[0]), policy.act(obs[0], goal[0]), atol=1e-5)


def test_onnxruntime_alone_runs_the_file(tmp_path: Path) -> None:
    """What a robot's computer runs, without Shepherd: named inputs and outputs."""
    policy = random_policy(7, 3, (16,), seed=0)
    save_onnx(policy, tmp_path / "policy.onnx")
    session = onnxruntime.InferenceSession(str(tmp_path / "policy.onnx"))
    assert [i.name for i in session.get_inputs()] == [OBSERVATION, GOAL]
    assert [o.name for o in session.get_outputs()] == [ACTION, ENV_ACTION]
    obs, goal = inputs(policy, 4)
    action, env_action = session.run(None, {OBSERVATION: obs, GOAL: goal})
    np.testing.assert_allclose(action, policy.act(obs, goal), atol=1e-5, rtol=0)
    np.testing.assert_allclose(env_action, policy.env_action(obs, goal), atol=1e-5, rtol=0)
    assert np.all(env_action >= policy.action_low) and np.all(env_action <= policy.action_high)


def test_files_that_are_not_shepherd_onnx_policies_are_refused(tmp_path: Path) -> None:
    with pytest.raises(OnnxPolicyError, match="does not exist"):
        load_onnx_policy(tmp_path / "missing.onnx")
    (tmp_path / "notes.onnx").write_text("not a model")
    with pytest.raises(OnnxPolicyError, match="cannot read ONNX policy"):
        load_onnx_policy(tmp_path / "notes.onnx")
    # An ONNX model, but no policy: nothing says what it is.
    x = helper.make_tensor_value_info("x", TensorProto.FLOAT, [None, 2])
    y = helper.make_tensor_value_info("y", TensorProto.FLOAT, [None, 2])
    graph = helper.make_graph([helper.make_node("Identity", ["x"], ["y"])], "g", [x], [y])
    model = helper.make_model(graph, opset_imports=[helper.make_opsetid("", 18)])
    model.ir_version = 8
    onnx.save(model, tmp_path / "other.onnx")
    with pytest.raises(OnnxPolicyError, match="not a Shepherd policy"):
        load_onnx_policy(tmp_path / "other.onnx")
