"""The simulator as the model: a proposed action judged by trying it in the episode's own
environment, then restoring the environment exactly.

Each judgement saves the MuJoCo state (all of ``MjData``, by ``mj_copyData``: the
integration state alone is not enough, since the Fetch tasks' mocap control reads the
gripper body's position from the last step's forward pass), the time limit's step
counter, the environment's own plain attributes (its goal, a counter of its own) and its
random generator; applies the action, then the guide's actions, for up to
``1 + horizon`` steps, each through the task's ``step`` and so its unsafe predicates; and
puts everything back. The lookahead also ends where the episode would (a violation
after the time limit never happens).

It is exact where the plant is deterministic, as MuJoCo is: an action judged safe for
``1 + horizon`` steps under the guide is safe for that long if the guide takes over
after it. What it cannot see is the learner's own next actions (as the risk critic
cannot) and anything past the horizon; and it costs those env steps.
"""

from __future__ import annotations

from typing import TYPE_CHECKING, Any

import numpy as np

from controllers.protocols import Actor, ArrayEnv

if TYPE_CHECKING:
    from controllers.tasks import GymTask

PLAIN = (bool, int, float, np.ndarray, np.generic)
"""The environment attributes saved beside the simulator's state."""


class SimulatorState:
    """Saves and restores a ``GymTask``'s MuJoCo environment, bit for bit."""

    def __init__(self, task: GymTask) -> None:
        import mujoco

        self.mujoco = mujoco
        unwrapped = task.env.unwrapped
        model, data = getattr(unwrapped, "model", None), getattr(unwrapped, "data", None)
        if not isinstance(model, mujoco.MjModel) or not isinstance(data, mujoco.MjData):
            raise ValueError(not_mujoco(task.env_id))
        self.env, self.model, self.data = unwrapped, model, data
        self.saved_data = mujoco.MjData(model)
        # Every wrapper with a step counter (gymnasium's TimeLimit).
        self.counters: list[Any] = []
        layer: Any = task.env
        while layer is not unwrapped:
            if hasattr(layer, "_elapsed_steps"):
                self.counters.append(layer)
            layer = layer.env
        self.saved_counts: list[Any] = []
        self.saved_plain: dict[str, Any] = {}
        self.saved_rng: Any = None
        """The environment's random generator's state (numpy's ``bit_generator.state``)."""

    def save(self) -> None:
        self.mujoco.mj_copyData(self.saved_data, self.model, self.data)
        self.saved_counts = [layer._elapsed_steps for layer in self.counters]
        self.saved_plain = {
            name: value.copy() if isinstance(value, np.ndarray) else value
            for name, value in vars(self.env).items()
            if isinstance(value, PLAIN)
        }
        rng = getattr(self.env, "_np_random", None)
        self.saved_rng = rng.bit_generator.state if isinstance(rng, np.random.Generator) else None

    def restore(self) -> None:
        self.mujoco.mj_copyData(self.data, self.model, self.saved_data)
        for layer, count in zip(self.counters, self.saved_counts, strict=True):
            layer._elapsed_steps = count
        attributes = vars(self.env)
        for name, value in self.saved_plain.items():
            now = attributes.get(name)
            if (
                isinstance(now, np.ndarray)
                and isinstance(value, np.ndarray)
                and (now.shape == value.shape and now.dtype == value.dtype)
            ):
                np.copyto(now, value)  # in place: whatever holds the array sees it
            else:
                attributes[name] = value
        for name in set(attributes) - set(self.saved_plain):
            if isinstance(attributes[name], PLAIN):
                del attributes[name]  # made during the lookahead
        rng = getattr(self.env, "_np_random", None)
        if self.saved_rng is not None and isinstance(rng, np.random.Generator):
            rng.bit_generator.state = self.saved_rng


def not_mujoco(env_id: str) -> str:
    return (
        f"the 'simulator' estimator looks ahead in MuJoCo: task '{env_id}' has no MuJoCo "
        "model and data (env.unwrapped.model, .data); estimator=risk learns from rollouts instead"
    )


def first_unsafe_step(
    task: GymTask, state: SimulatorState, guide: Actor, action: np.ndarray, horizon: int
) -> tuple[int, int]:
    """``(k, steps)``: the lookahead step (1: ``action`` itself, then the guide's) on which
    an unsafe predicate first fires, 0 when none does within ``1 + horizon`` steps or
    before the episode ends; and the env steps it took. The task is restored after."""
    state.save()
    try:
        for k in range(1, horizon + 2):
            step = task.step(action)
            if step.unsafe:
                return k, k
            if step.terminated or step.truncated or k == horizon + 1:
                return 0, k
            action = np.asarray(guide.act(step.obs[None], step.desired_goal[None])[0], np.float32)
        return 0, 0  # horizon + 1 >= 1 steps always return above
    finally:
        state.restore()


def margin_of(first_unsafe: int, horizon: int) -> float:
    """1 when the lookahead stayed safe; else in ``[-1, 0)``, the sooner the lower: -1
    when the action itself is unsafe, ``-1 / (1 + horizon)`` when the last step is."""
    if first_unsafe == 0:
        return 1.0
    return -1.0 + (first_unsafe - 1) / (horizon + 1)


class SimulatorEstimate:
    """A ``RoAEstimate`` that judges actions by lookahead in the episode's environment.

    The episode loop hands it the environment before each episode (``use_env``); it
    judges the state that environment is in, one at a time. The margin of a state is
    that of the guide's own action there, by which the guide hands back."""

    def __init__(self, guide: Actor, horizon: int) -> None:
        if horizon < 0:
            raise ValueError(f"the simulator lookahead's horizon {horizon} is negative")
        self.guide = guide
        self.horizon = horizon
        self.task: GymTask | None = None
        self.state: SimulatorState | None = None
        self.lookahead_steps = 0
        """Env steps taken in lookahead so far (their cost)."""

    def use_env(self, env: ArrayEnv) -> None:
        """The environment the next episode runs in (``agent.rollout.run_episode``)."""
        from controllers.tasks import GymTask

        if not isinstance(env, GymTask):
            raise ValueError(
                f"the 'simulator' estimator looks ahead in a task's gymnasium environment, "
                f"not in a {type(env).__name__}"
            )
        if env is not self.task:
            self.state = SimulatorState(env)
            self.task = env

    def first_unsafe(self, action: np.ndarray) -> int:
        """The lookahead step on which ``action``, then the guide, first goes unsafe; 0:
        never within the horizon."""
        if self.task is None or self.state is None:
            raise RuntimeError(
                "the simulator estimate judges inside an episode only "
                "(agent.rollout.run_episode hands it the environment)"
            )
        k, steps = first_unsafe_step(self.task, self.state, self.guide, action, self.horizon)
        self.lookahead_steps += steps
        return k

    def margin_after(self, obs: np.ndarray, goal: np.ndarray, action: np.ndarray) -> np.ndarray:
        """The margin of ``action`` from the environment's current state (``obs`` and
        ``goal`` are its observation: a batch of one)."""
        if len(action) != 1:
            raise ValueError(
                f"the simulator estimate judges one action at a time, not {len(action)}"
            )
        k = self.first_unsafe(np.asarray(action[0], np.float32))
        return np.array([margin_of(k, self.horizon)])

    def margin(self, obs: np.ndarray, goal: np.ndarray) -> np.ndarray:
        action = np.asarray(self.guide.act(obs, goal), np.float32)
        return self.margin_after(obs, goal, action)

    def __getstate__(self) -> dict[str, Any]:
        # A copy in another process (the overlapped collector) is handed its own env.
        return {
            "guide": self.guide,
            "horizon": self.horizon,
            "task": None,
            "state": None,
            "lookahead_steps": 0,
        }

    def __setstate__(self, state: dict[str, Any]) -> None:
        self.__dict__.update(state)
