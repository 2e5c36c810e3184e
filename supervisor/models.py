"""The symbolic models, by name, as problems for the model-based estimator.

A task names its model in its ``controllers.registry`` entry (``TaskFamily.model``);
``model_problem`` looks the name up here.
"""

from __future__ import annotations

from collections.abc import Callable

import mujoco
import numpy as np

from controllers import cartpole
from controllers.registry import task_families, task_family
from supervisor.lyapunov import ModelProblem, NoModelError

__all__ = [
    "MODEL_PROBLEMS",
    "NoModelError",
    "cartpole_problem",
    "model_problem",
    "tasks_with_model",
]


def cartpole_problem(p: cartpole.CartPoleParams = cartpole.PARAMS) -> ModelProblem:
    """The cart-pole under its LQR guide, in error coordinates ``e = s - s_goal``.

    The plant is the same at every goal position except for the rail's ends, so one
    estimate serves every goal: its safe box keeps the cart ``unsafe_position - goal_range``
    from its goal, which keeps it off the rail's end for every goal of the task.
    """
    import casadi as ca

    step = cartpole.discrete_step(p)
    k = cartpole.lqr_gain(p)
    e = ca.SX.sym("e", 4)
    closed_loop = ca.Function("closed_loop", [e], [step(e, -ca.mtimes(k, e))])
    a = ca.SX.sym("a", 1)
    open_loop = ca.Function("open_loop", [e, a], [step(e, a)])
    env = cartpole.CartPoleGoalEnv(p)
    model, data = env.model, env.data
    gain = k.ravel()

    def simulate(starts: np.ndarray, steps: int) -> np.ndarray:
        # The guide of the goal at 0 (the error is the state), inlined: this loop runs
        # some hundred thousand MuJoCo steps per estimate.
        out = np.empty((len(starts), steps + 1, 4))
        for i, start in enumerate(starts):
            env.set_state(start)
            out[i, 0] = env.state
            for t in range(steps):
                data.ctrl[0] = min(1.0, max(-1.0, -float(gain @ out[i, t])))
                mujoco.mj_step(model, data, nstep=p.frame_skip)
                out[i, t + 1] = (data.qpos[0], data.qpos[1], data.qvel[0], data.qvel[1])
            out[i, :, 1] = cartpole.wrap_angle(out[i, :, 1])
        return out

    x_room = p.unsafe_position - p.goal_range
    # A light weight on the cart's distance to its goal: with Q = I the ellipsoid reaches
    # only part of the rail room that the safe box allows.
    weights = np.array([0.01, 1.0, 1.0, 1.0])

    def unsafe(errors: np.ndarray) -> np.ndarray:
        return cartpole.is_unsafe(errors, p) | (np.abs(errors[..., 0]) > x_room)

    return ModelProblem(
        closed_loop=closed_loop,
        simulate=simulate,
        unsafe=unsafe,
        safe_bounds=np.array([x_room, p.unsafe_angle, np.inf, np.inf]),
        sample_box=np.array([x_room, p.unsafe_angle, 1.5, 3.0]),
        goal_to_state=cartpole.GOAL_TO_STATE,
        wrap_dims=(1,),
        lyapunov_weights=weights,
        open_loop=open_loop,
        fingerprint=repr((p, k.round(12).tolist(), weights.tolist())),
    )


MODEL_PROBLEMS: dict[str, Callable[[], ModelProblem]] = {"cartpole": cartpole_problem}
"""Model problems by model name, the name a task's registry entry gives."""


def tasks_with_model() -> list[str]:
    """The env ids, for messages and help, of the tasks whose model is defined here."""
    return sorted(i for t in task_families() if t.model in MODEL_PROBLEMS for i in t.env_ids)


def model_problem(env_id: str) -> ModelProblem:
    """The model problem of the model that ``env_id``'s registry entry names."""
    entry = task_family(env_id)
    name = None if entry is None else entry.model
    if name is None:
        raise NoModelError(
            f"task '{env_id}' has no symbolic model for the model-based RoA estimate "
            f"(tasks with one: {', '.join(tasks_with_model())}); to train supervised "
            "without one, set supervisor.estimator=classifier (or value)"
        )
    if name not in MODEL_PROBLEMS:
        raise NoModelError(
            f"task '{env_id}' names the model '{name}', which supervisor.models does not "
            f"define (models: {', '.join(sorted(MODEL_PROBLEMS))})"
        )
    return MODEL_PROBLEMS[name]()
