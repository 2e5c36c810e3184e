"""The risk critic's numpy forward, as the episode loop runs it every step, against the
textbook formula computed head by head: equal up to float rounding, at any depth and
batch size, inputs beyond the clip included."""

from __future__ import annotations

import pickle
from itertools import pairwise

import numpy as np
import pytest

from supervisor.risk_critic import INPUT_CLIP, RiskNet

OBS, GOAL, ACT = 25, 3, 4


def textbook(net: RiskNet, obs: np.ndarray, goal: np.ndarray, action: np.ndarray) -> np.ndarray:
    """``[heads, B]``: ``1 / (1 + exp(-MLP_k(clip((x - mean) / std))))``, one head at a time."""
    x = np.hstack([obs, goal, action]).astype(np.float64)
    x = np.clip((x - net.mean) / net.std, -INPUT_CLIP, INPUT_CLIP)
    out = []
    for k in range(net.weights[0].shape[0]):
        h = x
        for i, (w, b) in enumerate(zip(net.weights, net.biases, strict=True)):
            h = h @ w[k] + b[k]
            if i < len(net.weights) - 1:
                h = np.maximum(h, 0.0)
        out.append(1.0 / (1.0 + np.exp(-h[:, 0])))
    return np.array(out)


def random_net(rng: np.random.Generator, hidden: tuple[int, ...], heads: int = 2) -> RiskNet:
    sizes = [OBS + GOAL + ACT, *hidden, 1]
    return RiskNet(
        mean=rng.standard_normal(sizes[0]),
        std=rng.uniform(0.01, 2.0, sizes[0]),
        weights=tuple(
            rng.standard_normal((heads, a, b)) / np.sqrt(a) * 2 for a, b in pairwise(sizes)
        ),
        biases=tuple(rng.standard_normal((heads, 1, b)) for b in sizes[1:]),
    )


@pytest.mark.parametrize("hidden", [(), (32,), (128, 128), (16, 8, 4)])
@pytest.mark.parametrize("batch", [1, 5, 300])
def test_the_forward_equals_the_textbook_formula_up_to_rounding(hidden, batch) -> None:
    rng = np.random.default_rng(len(hidden) * 1000 + batch)
    net = random_net(rng, hidden)
    # float32 as the episode loop gives them, spread well past the clip.
    obs = (rng.standard_normal((batch, OBS)) * 4).astype(np.float32)
    goal = rng.standard_normal((batch, GOAL)).astype(np.float32)
    action = rng.uniform(-1, 1, (batch, ACT)).astype(np.float32)
    given = obs.copy()
    expected = textbook(net, obs, goal, action)
    heads = net.heads(obs, goal, action)
    assert heads.shape == (2, batch)
    np.testing.assert_allclose(heads, expected, rtol=1e-12, atol=1e-15)
    np.testing.assert_allclose(
        net.risk(obs, goal, action), expected.max(axis=0), rtol=1e-12, atol=1e-15
    )
    # The episode loop's call: one row at a time gives the batch's numbers.
    one = np.array(
        [net.risk(obs[i : i + 1], goal[i : i + 1], action[i : i + 1])[0] for i in range(batch)]
    )
    np.testing.assert_allclose(one, expected.max(axis=0), rtol=1e-12, atol=1e-15)
    # The standardisation, in place, works on its own copy, never on the caller's arrays.
    np.testing.assert_array_equal(obs, given)
    assert np.abs(obs).max() > INPUT_CLIP


def test_a_net_that_has_judged_travels_and_round_trips_as_it_was() -> None:
    rng = np.random.default_rng(7)
    net = random_net(rng, (32, 32))
    obs, goal, action = (rng.standard_normal((3, n)) for n in (OBS, GOAL, ACT))
    before = net.risk(obs, goal, action)
    copy = pickle.loads(pickle.dumps(net))  # how the overlapped collector gets it
    np.testing.assert_array_equal(copy.risk(obs, goal, action), before)
    arrays = net.to_arrays()
    assert sorted(arrays) == ["b0", "b1", "b2", "mean", "std", "w0", "w1", "w2"]
    np.testing.assert_array_equal(RiskNet.from_arrays(arrays).risk(obs, goal, action), before)
