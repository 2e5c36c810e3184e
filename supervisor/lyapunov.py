"""The model-based estimate: a Lyapunov level set, certified by optimisation, checked in simulation.

For a task with a symbolic model, the closed loop under the guide in error coordinates
is a casadi map ``e_next = F(e)`` with ``F(0) = 0``. The estimate is built in four steps:

1. Linearise: ``A = dF/de (0)``; the guide must make it stable (spectral radius < 1).
2. A quadratic Lyapunov function ``V(e) = e' P e`` from the discrete Lyapunov equation
   of the loop slowed down to ``A / r``, ``(A/r)' P (A/r) - P = -I`` (see
   ``lyapunov_matrix``), so that ``V`` decreases at one rate in every direction.
3. The largest level ``c`` on which ``V`` decreases along the *nonlinear* closed loop:
   ``c* = min V(e)`` subject to ``V(F(e)) - V(e) >= 0`` and ``e != 0``, solved by IPOPT
   from several starts (the problem is not convex; the smallest feasible local minimum
   is kept). Every state with ``V(e) < c*`` then has ``V(F(e)) < V(e)``, so the set
   ``{V <= c}`` is invariant and shrinks to the origin. The level is also capped so the
   set lies inside the task's safe box, ``c_safe = min_i b_i^2 / (P^-1)_ii``.
4. A check in the real simulator: states sampled inside the set are run under the guide;
   if any leaves the set or enters the unsafe set, the level is shrunk and the check
   repeated. The model and the simulator may differ; this is where the difference shows.

The report gives the conservatism: of the states in a box around the set that the guide
does bring back, the share that lies outside the estimate.
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable
from dataclasses import asdict, dataclass, field
from typing import Any

import numpy as np

from supervisor.estimate import LevelSetEstimate


class EstimateError(ValueError):
    """The estimate cannot be built: an unstable linearisation, or nothing certifiable."""


class NoModelError(ValueError):
    """The task has no symbolic model for the model-based estimate."""


@dataclass(frozen=True)
class ModelProblem:
    """What the model-based estimator needs of a task."""

    closed_loop: Any
    """casadi ``Function`` ``e [n] -> e_next [n]``: one control step under the guide."""
    simulate: Callable[[np.ndarray, int], np.ndarray]
    """The real simulator under the guide: ``e0 [N, n]``, steps -> ``[N, steps + 1, n]``."""
    unsafe: Callable[[np.ndarray], np.ndarray]
    """The task's unsafe predicate on error states ``[..., n]`` -> bool ``[...]``."""
    safe_bounds: np.ndarray
    """``[n]``: the level set must satisfy ``|e_i| <= safe_bounds[i]`` (inf: no bound)."""
    sample_box: np.ndarray
    """``[n]``: half-widths of the box that conservatism is measured in."""
    goal_to_state: np.ndarray
    wrap_dims: tuple[int, ...] = ()
    lyapunov_weights: np.ndarray | None = None
    """Diagonal of ``Q`` in the Lyapunov equation; None: ``I``. It shapes the ellipsoid:
    a light weight on a coordinate lets the set stretch along it."""
    open_loop: Any = None
    """casadi ``Function`` ``(e [n], a [m]) -> e_next``, actions in ``[-1, 1]``: for the
    takeover margin that no single action can cross. None: not computed."""
    fingerprint: str = ""
    """Everything the closed loop depends on (model constants, guide gains), for caching."""
    settle_tolerance: float = 0.02
    """A state is recovered when, at the end of the horizon, ``max |e_i|`` is below this."""


@dataclass(frozen=True)
class LyapunovSettings:
    rate: float | None = None
    """The contraction ``r`` that ``P`` is built for; None takes ``sqrt(rho(A))``."""
    starts: int = 24
    """IPOPT starts for the decrease condition."""
    check_samples: int = 200
    """States sampled inside the level set for the simulation check."""
    horizon: int = 250
    """Control steps each sampled state is simulated for."""
    shrink: float = 0.9
    """Factor a level is shrunk by when a sampled state escapes."""
    max_shrinks: int = 40
    conservatism_samples: int = 600
    seed: int = 0


@dataclass
class LyapunovReport:
    level: float
    level_decrease: float
    """``c*`` from IPOPT (inf when no start found a state where V does not decrease)."""
    level_safe: float
    """The largest level inside the safe box."""
    starts_feasible: int
    shrinks: int
    escaped_before_shrinking: int
    check_samples: int
    holds_in_simulation: float
    """Share of the sampled states inside the final set that the guide recovers."""
    conservatism: float
    """Share of the states the guide recovers (from the box) that lie outside the set."""
    recovered_in_box: float
    inside_in_box: float
    spectral_radius: float
    takeover_margin: float | None
    """The largest margin from which some action could still leave the set in one step:
    above it, every action lands inside. None without an open-loop model."""
    seconds: float
    settings: dict[str, Any] = field(default_factory=dict)


def linearise(closed_loop: Any, n: int) -> np.ndarray:
    import casadi as ca

    e = ca.SX.sym("e", n)
    return np.array(ca.Function("a_cl", [e], [ca.jacobian(closed_loop(e), e)])(np.zeros(n)))


def lyapunov_matrix(
    a_cl: np.ndarray, rate: float | None = None, weights: np.ndarray | None = None
) -> np.ndarray:
    """``P`` with ``(A/r)' P (A/r) - P = -Q``, ``r = sqrt(rho(A))`` unless ``rate`` is
    given, ``Q = diag(weights)`` (default ``I``).

    Then ``A' P A - P = -(1 - r^2) P - r^2 Q``: ``V`` falls by at least the share
    ``1 - r^2`` per step in every direction. With ``A' P A - P = -I`` alone, the slow
    directions of a lightly damped loop decrease by a share of about ``1/lambda_max(P)``,
    which the smallest nonlinearity overturns, and the level set comes out tiny.
    """
    from scipy.linalg import solve_discrete_lyapunov

    r = math.sqrt(float(np.max(np.abs(np.linalg.eigvals(a_cl))))) if rate is None else rate
    q = np.eye(len(a_cl)) if weights is None else np.diag(weights)
    # scipy solves a X a^H - X + q = 0; with a = A'/r that is (A/r)' X (A/r) - X + Q = 0.
    p = solve_discrete_lyapunov(a_cl.T / r, q)
    return 0.5 * (p + p.T)


def safe_level(p: np.ndarray, bounds: np.ndarray) -> float:
    """The largest ``c`` with ``{e' P e <= c}`` inside ``|e_i| <= bounds[i]``: over the
    ellipsoid, ``max e_i = sqrt(c (P^-1)_ii)``."""
    diag = np.diag(np.linalg.inv(p))
    finite = np.isfinite(bounds)
    if not finite.any():
        return math.inf
    return float(np.min(bounds[finite] ** 2 / diag[finite]))


def decrease_level(
    closed_loop: Any, p: np.ndarray, starts: int, scale: float, rng: np.random.Generator
) -> tuple[float, int]:
    """``min V(e)`` over the states where ``V`` does not decrease, by IPOPT from
    ``starts`` starting states; ``(c*, feasible starts)``, ``c* = inf`` if none."""
    import casadi as ca

    n = len(p)
    e = ca.SX.sym("e", n)
    v = ca.mtimes([e.T, p, e])
    e_next = closed_loop(e)
    v_next = ca.mtimes([e_next.T, p, e_next])
    floor = 1e-6 * scale
    # The decrease condition is divided by V so that it is of order one at every scale.
    g = ca.vertcat((v_next - v) / v, v)
    solver = ca.nlpsol(
        "level",
        "ipopt",
        {"x": e, "f": v / scale, "g": g},
        {"ipopt.print_level": 0, "ipopt.sb": "yes", "print_time": 0, "ipopt.max_iter": 500},
    )
    check = ca.Function("check", [e], [v, v_next])
    chol = np.linalg.cholesky(p)
    best, feasible = math.inf, 0
    for _ in range(starts):
        direction = rng.standard_normal(n)
        direction /= np.linalg.norm(direction)
        # Starting levels spread over three decades around the scale.
        level = scale * 10 ** rng.uniform(-2.0, 1.0)
        x0 = np.linalg.solve(chol.T, direction) * math.sqrt(level)
        sol = solver(x0=x0, lbg=[0.0, floor], ubg=[math.inf, math.inf])
        x = np.array(sol["x"]).ravel()
        v_x, v_next_x = (float(t) for t in check(x))
        if v_x >= floor * 0.999 and v_next_x - v_x >= -1e-6 * v_x:
            feasible += 1
            best = min(best, v_x)
    return best, feasible


def one_step_reach(
    open_loop: Any, p: np.ndarray, level: float, starts: int, rng: np.random.Generator
) -> float:
    """``max V(F(e, a))`` over ``V(e) <= level`` and actions in ``[-1, 1]``, by IPOPT
    from ``starts`` starts (a lower bound on the true maximum, as any local search)."""
    import casadi as ca

    n = len(p)
    m = open_loop.size1_in(1)
    e = ca.SX.sym("e", n)
    a = ca.SX.sym("a", m)
    e_next = open_loop(e, a)
    v_next = ca.mtimes([e_next.T, p, e_next])
    solver = ca.nlpsol(
        "reach",
        "ipopt",
        {"x": ca.vertcat(e, a), "f": -v_next / level, "g": ca.mtimes([e.T, p, e]) / level},
        {"ipopt.print_level": 0, "ipopt.sb": "yes", "print_time": 0, "ipopt.max_iter": 300},
    )
    best = 0.0
    for x0_e in sample_in_level_set(p, level, starts, rng):
        x0 = np.concatenate([x0_e, rng.uniform(-1.0, 1.0, m)])
        sol = solver(
            x0=x0, lbx=[-np.inf] * n + [-1.0] * m, ubx=[np.inf] * n + [1.0] * m, lbg=0.0, ubg=1.0
        )
        x = np.array(sol["x"]).ravel()
        if float(x[:n] @ p @ x[:n]) <= level * (1 + 1e-6):
            best = max(best, float(-sol["f"]) * level)
    return best


def certified_takeover_margin(
    open_loop: Any, p: np.ndarray, level: float, starts: int, rng: np.random.Generator
) -> float:
    """The smallest margin ``1 - t / level`` such that from ``V(e) <= t`` no action leaves
    ``{V <= level}`` in one step, by bisection on ``t``."""
    low, high = 0.0, level
    for _ in range(10):
        mid = 0.5 * (low + high)
        if one_step_reach(open_loop, p, mid, starts, rng) <= level:
            low = mid
        else:
            high = mid
    return 1.0 - low / level


def sample_in_level_set(
    p: np.ndarray, level: float, count: int, rng: np.random.Generator
) -> np.ndarray:
    """Half uniform in ``{e' P e <= level}``, half just inside its boundary, where an
    escape is likeliest."""
    n = len(p)
    direction = rng.standard_normal((count, n))
    direction /= np.linalg.norm(direction, axis=1, keepdims=True)
    radius = rng.random(count) ** (1.0 / n)
    radius[count // 2 :] = 0.999
    chol = np.linalg.cholesky(p)
    unit = direction * radius[:, None]
    return np.linalg.solve(chol.T, unit.T).T * math.sqrt(level)


def _escaped(trajectories: np.ndarray, p: np.ndarray, level: float, unsafe: Callable) -> np.ndarray:
    v = np.einsum("nti,ij,ntj->nt", trajectories, p, trajectories)
    return (v.max(axis=1) > level * (1 + 1e-6)) | unsafe(trajectories).any(axis=1)


def _recovered(trajectories: np.ndarray, problem: ModelProblem) -> np.ndarray:
    settled = np.abs(trajectories[:, -1]).max(axis=1) <= problem.settle_tolerance
    return settled & ~problem.unsafe(trajectories).any(axis=1)


def estimate_level_set(
    problem: ModelProblem, settings: LyapunovSettings = LyapunovSettings()
) -> tuple[LevelSetEstimate, LyapunovReport]:
    started = time.perf_counter()
    rng = np.random.default_rng(settings.seed)
    n = len(problem.safe_bounds)
    a_cl = linearise(problem.closed_loop, n)
    radius = float(np.max(np.abs(np.linalg.eigvals(a_cl))))
    if radius >= 1.0:
        raise EstimateError(
            "the guide does not stabilise the linearised closed loop "
            f"(spectral radius {radius:.3f})"
        )
    p = lyapunov_matrix(a_cl, settings.rate, problem.lyapunov_weights)
    c_safe = safe_level(p, problem.safe_bounds)
    scale = c_safe if math.isfinite(c_safe) else float(np.trace(p))
    c_dec, feasible = decrease_level(problem.closed_loop, p, settings.starts, scale, rng)
    level = min(c_dec, c_safe)
    if not math.isfinite(level):
        raise EstimateError("no bound on the level set: give the task a safe box")

    unit = sample_in_level_set(p, 1.0, settings.check_samples, rng)
    shrinks, first_escaped = 0, None
    while True:
        trajectories = problem.simulate(unit * math.sqrt(level), settings.horizon)
        escaped = _escaped(trajectories, p, level, problem.unsafe)
        if first_escaped is None:
            first_escaped = int(escaped.sum())
        if not escaped.any():
            break
        if shrinks >= settings.max_shrinks:
            raise EstimateError(
                f"sampled states still escape after {shrinks} shrinks; the model and the "
                "simulator disagree"
            )
        level *= settings.shrink
        shrinks += 1
    holds = float(_recovered(trajectories, problem).mean())

    box = rng.uniform(-1.0, 1.0, (settings.conservatism_samples, n)) * problem.sample_box
    recovered = _recovered(problem.simulate(box, settings.horizon), problem)
    inside = np.einsum("ni,ij,nj->n", box, p, box) <= level
    conservatism = float((recovered & ~inside).sum() / max(1, recovered.sum()))
    takeover = None
    if problem.open_loop is not None:
        takeover = certified_takeover_margin(problem.open_loop, p, level, settings.starts, rng)
    estimate = LevelSetEstimate(p, level, problem.goal_to_state, problem.wrap_dims)
    report = LyapunovReport(
        level=level,
        level_decrease=c_dec,
        level_safe=c_safe,
        starts_feasible=feasible,
        shrinks=shrinks,
        escaped_before_shrinking=first_escaped,
        check_samples=settings.check_samples,
        holds_in_simulation=holds,
        conservatism=conservatism,
        recovered_in_box=float(recovered.mean()),
        inside_in_box=float(inside.mean()),
        spectral_radius=radius,
        takeover_margin=takeover,
        seconds=round(time.perf_counter() - started, 2),
        settings=asdict(settings),
    )
    return estimate, report
