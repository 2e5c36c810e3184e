"""The model-based estimate on a system whose answer is known exactly, and on the cart-pole.

The scalar plant ``x+ = a x + b sat(u)`` under ``u = -x`` (``a = 1.2``, ``b = 1``) is
linear, ``x+ = 0.2 x``, for ``|x| <= 1``; beyond, ``x+ = 1.2 x - sign(x)``, which shrinks
``|x|`` exactly while ``|x| < b / (a - 1) = 5``. Every quadratic ``V = p x^2`` therefore
decreases exactly on ``|x| < 5``: the largest certified level is ``25 p``, and the true
region of attraction is that same interval, so the estimate has no conservatism.
"""

from __future__ import annotations

import math

import casadi as ca
import numpy as np
import pytest

from supervisor.lyapunov import (
    LyapunovSettings,
    ModelProblem,
    estimate_level_set,
    lyapunov_matrix,
    safe_level,
)

A, B = 1.2, 1.0
FAST = LyapunovSettings(starts=8, check_samples=60, horizon=120, conservatism_samples=400)


def saturated_loop(b: float) -> ModelProblem:
    x = ca.SX.sym("x", 1)
    closed_loop = ca.Function("loop", [x], [A * x + B * ca.fmin(ca.fmax(-x, -1.0), 1.0)])

    def simulate(starts: np.ndarray, steps: int) -> np.ndarray:
        # The "simulator" may differ from the model in its actuator strength b.
        out = [starts]
        for _ in range(steps):
            out.append(A * out[-1] + b * np.clip(-out[-1], -1.0, 1.0))
        return np.stack(out, axis=1)

    return ModelProblem(
        closed_loop=closed_loop,
        simulate=simulate,
        unsafe=lambda e: np.abs(e[..., 0]) > 50.0,
        safe_bounds=np.array([10.0]),
        sample_box=np.array([8.0]),
        goal_to_state=np.zeros((0, 1)),
        settle_tolerance=1e-3,
    )


def test_lyapunov_matrix_solves_the_scaled_equation() -> None:
    a_cl = np.array([[0.9, 0.2], [0.0, 0.5]])
    p = lyapunov_matrix(a_cl)
    r2 = 0.9
    np.testing.assert_allclose(a_cl.T @ p @ a_cl / r2 - p, -np.eye(2), atol=1e-10)
    assert np.all(np.linalg.eigvalsh(p) > 0)
    # Scalar: A_cl = 0.2, r^2 = 0.2, p = 1 / (1 - 0.2).
    assert lyapunov_matrix(np.array([[0.2]]))[0, 0] == pytest.approx(1.25)


def test_safe_level_fits_the_ellipse_in_the_box() -> None:
    p = np.diag([1.0, 4.0])
    # {x^2 + 4 y^2 <= c} reaches x = sqrt(c), y = sqrt(c)/2: the box |x|<=3, |y|<=1 allows c = 4.
    assert safe_level(p, np.array([3.0, 1.0])) == pytest.approx(4.0)
    assert safe_level(p, np.array([np.inf, np.inf])) == math.inf


def test_certified_level_is_the_exact_one_and_holds_in_simulation() -> None:
    estimate, report = estimate_level_set(saturated_loop(B), FAST)
    p = 1.25
    assert estimate.p[0, 0] == pytest.approx(p)
    assert report.level_decrease == pytest.approx(25 * p, rel=1e-4)
    assert report.level_safe == pytest.approx(100 * p)
    assert report.shrinks == 0 and report.holds_in_simulation == 1.0
    assert report.starts_feasible >= 1
    assert report.conservatism < 0.01  # the estimate is the whole region of attraction


def test_level_is_shrunk_until_no_sampled_state_escapes() -> None:
    # A weaker actuator in the simulator (b = 0.8) than in the model: the true region is
    # |x| < 0.8 / 0.2 = 4, i.e. V < 20, while the model certifies V < 31.25. Shrinking by
    # 0.9 gives 31.25 * 0.9^4 = 20.5 (still escapes) and then 31.25 * 0.9^5 = 18.45.
    estimate, report = estimate_level_set(saturated_loop(0.8), FAST)
    assert report.escaped_before_shrinking > 0
    assert report.shrinks == 5
    assert estimate.level == pytest.approx(31.25 * 0.9**5, rel=1e-4)
    assert report.holds_in_simulation == 1.0


def test_cartpole_estimate_is_certified_and_holds_in_mujoco() -> None:
    from controllers import cartpole
    from supervisor.models import cartpole_problem

    settings = LyapunovSettings(starts=6, check_samples=40, horizon=300, conservatism_samples=60)
    estimate, report = estimate_level_set(cartpole_problem(), settings)
    assert report.spectral_radius < 1.0
    assert 0 < estimate.level <= min(report.level_decrease, report.level_safe)
    assert report.holds_in_simulation == 1.0
    # The set lies inside the safe box: the pole within its angle limit, the cart off the rail ends.
    extent = np.sqrt(estimate.level * np.diag(np.linalg.inv(estimate.p)))
    assert extent[1] <= cartpole.PARAMS.unsafe_angle
    assert extent[0] <= cartpole.PARAMS.unsafe_position - cartpole.PARAMS.goal_range
    # The LQR guide at the goal, with the state at the centre, is deep inside.
    goal = np.array([[0.3, 0.0]])
    assert estimate.margin(np.array([[0.3, 0.0, 0.0, 0.0]]), goal)[0] == pytest.approx(1.0)
    assert estimate.margin(np.array([[0.3, 0.6, 0.0, 0.0]]), goal)[0] < 0.0
