"""The classifier estimate: a fit on a hand-built separable dataset, its threshold on
hand-built probabilities, its margin, determinism, and the held-out measure."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from supervisor.classifier_estimate import (
    ClassifierEstimate,
    ClassifierSettings,
    LogisticMLP,
    fit_classifier,
    probability_threshold,
)
from supervisor.estimate import measure

SMALL = ClassifierSettings(hidden=(16, 16), epochs=60)


def half_space(n: int, seed: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The guide 'recovers' exactly where ``obs_0 + goal_1 > 0.2``: a boundary that needs
    both inputs, on features of different scales (the normalisation's job)."""
    rng = np.random.default_rng(seed)
    obs = rng.uniform(-1, 1, (n, 4)) * np.array([1.0, 10.0, 0.1, 1.0])
    goal = rng.uniform(-1, 1, (n, 2))
    return obs, goal, obs[:, 0] + goal[:, 1] > 0.2


def test_the_classifier_learns_a_half_space_and_its_margin_has_the_sign_of_the_side() -> None:
    obs, goal, y = half_space(800, seed=0)
    estimate, fit = fit_classifier(obs, goal, y, precision=0.95, seed=0, settings=SMALL)
    assert fit.fit_states == 600 and fit.threshold_states == 200
    assert fit.fit_accuracy > 0.97
    assert fit.calibration.precision >= 0.95
    test_obs, test_goal, test_y = half_space(2000, seed=1)
    p = estimate.net.probability(test_obs, test_goal)
    assert ((p >= 0.5) == test_y).mean() > 0.95
    # Away from the boundary the margin is positive on the recovering side and negative
    # on the other; near 1 deep inside.
    s = test_obs[:, 0] + test_goal[:, 1] - 0.2
    margin = estimate.margin(test_obs, test_goal)
    assert (margin[s > 0.3] > 0).all()
    assert (margin[s < -0.3] < 0).all()
    assert margin[s > 1.0].min() > 0.9
    held_out = measure(margin, test_y)
    # The promise (0.95) is on the threshold split; on new states it holds to sampling error.
    assert held_out.precision > 0.85 and held_out.coverage > 0.95


def test_the_fit_is_deterministic_given_its_seed() -> None:
    obs, goal, y = half_space(300, seed=2)
    torch.manual_seed(123)
    a, fit_a = fit_classifier(obs, goal, y, precision=0.9, seed=5, settings=SMALL)
    torch.manual_seed(456)  # the global generator neither matters nor is consumed
    b, fit_b = fit_classifier(obs, goal, y, precision=0.9, seed=5, settings=SMALL)
    assert fit_a == fit_b and a.threshold == b.threshold
    for name, array in a.net.to_arrays().items():
        np.testing.assert_array_equal(array, b.net.to_arrays()[name])
    c, _ = fit_classifier(obs, goal, y, precision=0.9, seed=6, settings=SMALL)
    assert not np.array_equal(c.net.weights[0], a.net.weights[0])


def test_the_threshold_is_the_lowest_probability_with_the_asked_precision() -> None:
    p = np.array([0.99, 0.95, 0.9, 0.8, 0.7, 0.6, 0.5, 0.4, 0.3, 0.2])
    recovered = np.array([1, 1, 1, 1, 0, 1, 1, 0, 0, 0], bool)
    # Top-k precisions: 1, 1, 1, 1, .8, .83, .86, .75, .67, .6.
    cal = probability_threshold(p, recovered, precision=0.85, min_inside=1)
    assert cal.threshold == 0.5 and cal.precision == pytest.approx(6 / 7)
    assert probability_threshold(p, recovered, 1.0, min_inside=1).threshold == 0.8
    assert probability_threshold(p, recovered, 0.6, min_inside=1).threshold == 0.2
    with pytest.raises(ValueError, match="no value threshold"):
        probability_threshold(p, ~recovered, 0.9, min_inside=1)
    # Only states the network is certain of qualify: no margin can be scaled to p0 = 1.
    certain = np.array([1.0, 1.0, 0.5, 0.4])
    with pytest.raises(ValueError, match="only states with p = 1"):
        probability_threshold(certain, np.array([1, 1, 0, 0], bool), 0.9, min_inside=1)


def test_margin_is_one_at_p_one_zero_on_the_threshold_and_negative_below() -> None:
    # One input, logit = x: p = sigmoid(x).
    net = LogisticMLP(np.zeros(1), np.ones(1), (np.ones((1, 1)),), (np.zeros(1),))
    estimate = ClassifierEstimate(net, threshold=0.5)
    x = np.array([[0.0], [4.9], [-2.0]])
    p = 1 / (1 + np.exp(-np.array([0.0, 4.9, -2.0])))
    np.testing.assert_allclose(estimate.margin(x, np.zeros((3, 0))), (p - 0.5) / 0.5)
    # Inputs are clipped to 5 standard deviations: no overflow, no extrapolation.
    far = net.probability(np.array([[-1e3], [1e3]]), np.zeros((2, 0)))
    np.testing.assert_allclose(far, [1 / (1 + np.exp(5.0)), 1 / (1 + np.exp(-5.0))])
    for bad in (0.0, 1.0):
        with pytest.raises(ValueError, match="not in \\(0, 1\\)"):
            ClassifierEstimate(net, threshold=bad)


def test_measure_counts_precision_coverage_and_inside() -> None:
    m = measure(np.array([0.5, 0.0, -0.1, -1.0, 0.2]), np.array([1, 0, 1, 0, 1], bool))
    assert m.states == 5 and m.inside == pytest.approx(3 / 5)
    assert m.precision == pytest.approx(2 / 3) and m.coverage == pytest.approx(2 / 3)
    assert m.recovered == pytest.approx(3 / 5)
