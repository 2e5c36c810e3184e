"""The numpy actor that collection runs: a step's float32 fast path gives the bits the
general path gives (normalise each input, clip, concatenate, the MLP), NaN and clipping
included, and other dtypes take the general path."""

from __future__ import annotations

import numpy as np

from agent.policy import PolicySnapshot


def snapshot(rng: np.random.Generator) -> PolicySnapshot:
    sizes = [(28, 16), (16, 8), (8, 4)]
    weights = []
    for n_in, n_out in sizes:
        weights += [
            rng.standard_normal((n_in, n_out)).astype(np.float32),
            rng.standard_normal(n_out).astype(np.float32),
        ]
    return PolicySnapshot(
        version=1,
        weights=tuple(weights),
        obs_mean=rng.standard_normal(25).astype(np.float32),
        obs_std=(rng.random(25) + 0.01).astype(np.float32),
        goal_mean=rng.standard_normal(3).astype(np.float32),
        goal_std=(rng.random(3) + 0.01).astype(np.float32),
        clip=5.0,
    )


def general(p: PolicySnapshot, obs: np.ndarray, goal: np.ndarray) -> np.ndarray:
    """``act`` as it reads for any dtype."""
    obs_n = np.clip((obs - p.obs_mean) / p.obs_std, -p.clip, p.clip)
    goal_n = np.clip((goal - p.goal_mean) / p.goal_std, -p.clip, p.clip)
    h = np.concatenate([obs_n, goal_n], axis=-1, dtype=np.float32)
    for i in range(3):
        h = h @ p.weights[2 * i] + p.weights[2 * i + 1]
        if i < 2:
            h = np.maximum(h, 0.0)
    return np.tanh(h)


def test_a_step_of_float32_inputs_acts_to_the_bit_as_the_general_path():
    rng = np.random.default_rng(0)
    p = snapshot(rng)
    for k in range(2000):
        scale = 10 ** rng.uniform(-3, 3)  # inside and far outside the clip
        obs = (scale * rng.standard_normal((1, 25))).astype(np.float32)
        goal = (scale * rng.standard_normal((1, 3))).astype(np.float32)
        if k % 50 == 0:
            obs[0, k % 25] = np.nan
        assert p.act(obs, goal).tobytes() == general(p, obs, goal).tobytes()
    batch = (
        rng.standard_normal((64, 25)).astype(np.float32),
        rng.standard_normal((64, 3)).astype(np.float32),
    )
    assert p.act(*batch).tobytes() == general(p, *batch).tobytes()


def test_float64_inputs_are_normalised_before_they_are_cast():
    rng = np.random.default_rng(1)
    p = snapshot(rng)
    obs, goal = rng.standard_normal((1, 25)) * 1e3, rng.standard_normal((1, 3))
    assert p.act(obs, goal).tobytes() == general(p, obs, goal).tobytes()
