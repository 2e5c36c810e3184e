"""The model-based estimate looked ahead: the states from which the guide reaches the level set.

The certified level set ``{V <= c}`` is invariant under the guide and contracts to the
goal, but a quadratic set is a small part of what the guide recovers from (for the
cart-pole, its conservatism is 0.93). Every state from which the guide, run on the
model for ``horizon`` steps, stays inside the safe box and ends inside the level set is
recovered too: from there the level set's own certificate takes over. This is the
``horizon``-step backward-reachable set of the level set under the guide, a standard way
to enlarge a terminal set (as in model predictive control), and it is a certificate per
state, as good as the model (which matches the simulator: tests/controllers).

The margin of a state is that of its predicted end state, ``1 - V(e_H) / c``; a
predicted path that leaves the safe box gives a negative margin, ``1 - w`` with ``w > 1``
its worst excursion relative to the box. The set is invariant under the guide: the
prediction from the guide's next state is the one from this state, one step further,
inside the invariant level set.

``margin_after`` judges an action rather than a state: the margin of the state the
model predicts after ``action``. The takeover rule then lets a proposed action through
only if the guide could still recover after it, which no one-step margin of the state
alone can say without being as conservative as the worst action.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np

from supervisor.estimate import LevelSetEstimate
from supervisor.lyapunov import ModelProblem


@dataclass(frozen=True)
class PredictedLevelSet:
    """``LevelSetEstimate`` seen ``horizon`` guide steps ahead on the task's model."""

    level_set: LevelSetEstimate
    horizon: int
    predict: Any
    """casadi ``Function`` ``e [n] -> margin``: the predicted margin of one error state."""
    step: Any
    """casadi ``Function`` ``(e [n], a [m]) -> e_next``: one step of the open loop."""

    @classmethod
    def of(
        cls, problem: ModelProblem, level_set: LevelSetEstimate, horizon: int
    ) -> PredictedLevelSet:
        import casadi as ca

        if horizon < 1:
            raise ValueError(
                f"a predicted estimate needs a horizon of 1 step or more, got {horizon}"
            )
        if problem.open_loop is None:
            raise ValueError("a predicted estimate needs the task's open-loop model")
        n = level_set.p.shape[0]
        e = ca.SX.sym("e", n)
        bounded = np.flatnonzero(np.isfinite(problem.safe_bounds))
        worst = ca.SX(-np.inf)
        x = e
        for _ in range(horizon):
            x = problem.closed_loop(x)
            for i in bounded:
                worst = ca.fmax(worst, ca.fabs(x[int(i)]) / float(problem.safe_bounds[i]))
        end_margin = 1.0 - ca.mtimes([x.T, ca.DM(level_set.p), x]) / level_set.level
        # Safe all the way: the end state's margin. Out of the box at some step: negative,
        # by how far, and never above what the end state says.
        margin = ca.if_else(worst > 1.0, ca.fmin(end_margin, 1.0 - worst), end_margin)
        predict = ca.Function("predicted_margin", [e], [margin])
        return cls(level_set, horizon, predict, problem.open_loop)

    def _predicted(self, errors: np.ndarray) -> np.ndarray:
        if len(errors) == 1:  # the supervisor's call, every step: no map to build
            return np.array([float(self.predict(errors[0]))])
        return np.asarray(self.predict.map(len(errors))(errors.T), np.float64).ravel()

    def margin(self, obs: np.ndarray, goal: np.ndarray) -> np.ndarray:
        return self._predicted(self.level_set.error(obs, goal))

    def margin_after(self, obs: np.ndarray, goal: np.ndarray, action: np.ndarray) -> np.ndarray:
        """The margin of the state the model predicts after ``action`` (batched)."""
        errors = self.level_set.error(obs, goal)
        actions = np.asarray(action, np.float64).reshape(len(errors), -1)
        if len(errors) == 1:
            nxt = np.asarray(self.step(errors[0], actions[0]), np.float64).T
        else:
            nxt = np.asarray(self.step.map(len(errors))(errors.T, actions.T), np.float64).T
        for d in self.level_set.wrap_dims:
            nxt[:, d] = (nxt[:, d] + np.pi) % (2 * np.pi) - np.pi
        return self._predicted(nxt)


def measure_predicted(
    problem: ModelProblem,
    predicted: PredictedLevelSet,
    samples: int = 600,
    horizon: int = 250,
    seed: int = 0,
) -> dict[str, Any]:
    """The looked-ahead estimate against the simulator, as the level set's conservatism is
    measured: ``samples`` states uniform in the task's sample box, run under the guide for
    ``horizon`` steps; recovered when never unsafe and within ``settle_tolerance`` at the
    end. The level set alone is measured on the same states, beside it."""
    rng = np.random.default_rng(seed)
    box = rng.uniform(-1.0, 1.0, (samples, len(problem.safe_bounds))) * problem.sample_box
    paths = problem.simulate(box, horizon)
    safe = ~problem.unsafe(paths).any(axis=1)
    settled = np.abs(paths[:, -1]).max(axis=1) <= problem.settle_tolerance
    recovered = settled & safe
    # Recovered but slow: still converging at the horizon, never unsafe, inside the level
    # set at its end, which is invariant. The settle tolerance calls these unrecovered.
    converging = safe & (predicted.level_set.value(paths[:, -1]) <= predicted.level_set.level)
    goal = np.zeros((samples, predicted.level_set.goal_to_state.shape[0]))
    inside = predicted.margin(box, goal) >= 0.0
    inside_level_set = predicted.level_set.margin(box, goal) >= 0.0

    def share(a: np.ndarray, b: np.ndarray) -> float:
        return float((a & b).sum() / max(1, b.sum()))

    return {
        "lookahead": predicted.horizon,
        "samples": samples,
        "recovered_in_box": float(recovered.mean()),
        "inside_in_box": float(inside.mean()),
        "conservatism": 1.0 - share(inside, recovered),
        "precision": share(recovered, inside),
        "precision_converging": share(converging, inside),
        "level_set_inside_in_box": float(inside_level_set.mean()),
        "level_set_conservatism": 1.0 - share(inside_level_set, recovered),
    }
