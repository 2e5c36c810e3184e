"""CartPoleGoal: a goal-conditioned, sparse-reward cart-pole on MuJoCo, with its model and guide.

The cart must bring itself to a goal position on the rail while the pole stays up,
under a force limit. The task has what the model-based supervisor needs: a symbolic
model (casadi) that matches the simulator, an LQR guide designed from that model, and
an unsafe set (the pole past its angle limit, or the cart at the end of its rail).

State ``s = [x, theta, x_dot, theta_dot]``: cart position (m), pole angle from upright
(rad, positive tips the pole towards +x), and their rates. The goal is ``[x_goal, 0]``:
the achieved goal is ``[x, theta]``, so a goal is reached only with the pole up.
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import cache
from typing import Any

import gymnasium as gym
import mujoco
import numpy as np

ENV_ID = "CartPoleGoal-v0"
MAX_EPISODE_STEPS = 100


@dataclass(frozen=True)
class CartPoleParams:
    """Physical constants, shared by the MJCF model and the casadi model."""

    cart_mass: float = 1.0
    pole_mass: float = 0.1
    pole_com: float = 0.5
    """Distance from the hinge to the pole's centre of mass (m); the pole is twice as long."""
    force_limit: float = 5.0
    """Largest force on the cart (N): action 1 is this force."""
    gravity: float = 9.81
    timestep: float = 0.005
    """MuJoCo's integration step (RK4)."""
    frame_skip: int = 4
    """Integration steps per control step: control runs at 50 Hz."""
    rail_limit: float = 1.0
    """The rail's end stops, at +-rail_limit (m)."""
    unsafe_angle: float = 0.5
    """The pole is down (unsafe) past this angle (rad)."""
    unsafe_position: float = 0.95
    """The cart is at the end of its rail (unsafe) past this position (m)."""
    goal_range: float = 0.3
    """Goals are drawn uniformly from [-goal_range, goal_range] (m)."""
    position_tolerance: float = 0.05
    angle_tolerance: float = 0.2

    @property
    def pole_inertia(self) -> float:
        """About the centre of mass, across the hinge: a thin uniform rod of length 2 l."""
        return self.pole_mass * (2 * self.pole_com) ** 2 / 12

    @property
    def dt(self) -> float:
        return self.timestep * self.frame_skip


PARAMS = CartPoleParams()


def mjcf(p: CartPoleParams = PARAMS) -> str:
    """The MJCF model. Inertias are stated, not derived from geoms, so that the casadi
    model can use exactly the same numbers; geoms collide with nothing."""
    i = p.pole_inertia
    return f"""
<mujoco model="cartpole_goal">
  <option timestep="{p.timestep}" integrator="RK4" gravity="0 0 {-p.gravity}"/>
  <default>
    <geom contype="0" conaffinity="0"/>
    <joint damping="0" armature="0" frictionloss="0"/>
  </default>
  <worldbody>
    <geom name="rail" type="capsule" fromto="{-p.rail_limit} 0 0 {p.rail_limit} 0 0"
          size="0.01"/>
    <body name="cart">
      <joint name="slider" type="slide" axis="1 0 0" limited="true"
             range="{-p.rail_limit} {p.rail_limit}"/>
      <inertial pos="0 0 0" mass="{p.cart_mass}" diaginertia="0.01 0.01 0.01"/>
      <geom name="cart" type="box" size="0.1 0.05 0.05"/>
      <body name="pole">
        <joint name="hinge" type="hinge" axis="0 1 0"/>
        <inertial pos="0 0 {p.pole_com}" mass="{p.pole_mass}" diaginertia="{i} {i} 1e-6"/>
        <geom name="pole" type="capsule" fromto="0 0 0 0 0 {2 * p.pole_com}" size="0.02"/>
      </body>
    </body>
  </worldbody>
  <actuator>
    <motor name="push" joint="slider" gear="{p.force_limit}" ctrllimited="true"
           ctrlrange="-1 1"/>
  </actuator>
</mujoco>
"""


def wrap_angle(theta: np.ndarray) -> np.ndarray:
    return (theta + np.pi) % (2 * np.pi) - np.pi


def is_unsafe(state: np.ndarray, p: CartPoleParams = PARAMS) -> np.ndarray:
    """The task's own unsafe predicate, batched over ``state [..., 4]``."""
    state = np.asarray(state)
    theta = wrap_angle(state[..., 1])
    return (np.abs(theta) > p.unsafe_angle) | (np.abs(state[..., 0]) > p.unsafe_position)


class CartPoleGoalEnv(gym.Env):
    """The gymnasium environment; registered as ``CartPoleGoal-v0``."""

    metadata: dict[str, Any] = {"render_modes": []}  # noqa: RUF012 (gymnasium's convention)

    def __init__(self, params: CartPoleParams = PARAMS) -> None:
        self.params = params
        self.model = mujoco.MjModel.from_xml_string(mjcf(params))
        self.data = mujoco.MjData(self.model)
        box = np.inf * np.ones(4, np.float32)
        goal_box = np.array([params.rail_limit, np.pi], np.float32)
        self.observation_space = gym.spaces.Dict(
            {
                "observation": gym.spaces.Box(-box, box, dtype=np.float32),
                "achieved_goal": gym.spaces.Box(-goal_box, goal_box, dtype=np.float32),
                "desired_goal": gym.spaces.Box(-goal_box, goal_box, dtype=np.float32),
            }
        )
        self.action_space = gym.spaces.Box(-1.0, 1.0, (1,), np.float32)
        self.goal = np.zeros(2)

    @property
    def state(self) -> np.ndarray:
        d = self.data
        return np.array([d.qpos[0], wrap_angle(d.qpos[1]), d.qvel[0], d.qvel[1]])

    def set_state(self, state: np.ndarray) -> None:
        """Place the plant at ``state`` (for estimating a region of attraction)."""
        self.data.qpos[:] = state[:2]
        self.data.qvel[:] = state[2:]
        self.data.ctrl[:] = 0.0
        mujoco.mj_forward(self.model, self.data)

    def _obs(self) -> dict[str, np.ndarray]:
        s = self.state
        return {
            "observation": s.astype(np.float32),
            "achieved_goal": s[:2].astype(np.float32),
            "desired_goal": self.goal.astype(np.float32),
        }

    def reset(
        self, *, seed: int | None = None, options: dict[str, Any] | None = None
    ) -> tuple[dict[str, np.ndarray], dict[str, Any]]:
        super().reset(seed=seed)
        rng = self.np_random
        mujoco.mj_resetData(self.model, self.data)
        start = rng.uniform(-0.05, 0.05, 4)
        start[0] = rng.uniform(-0.1, 0.1)
        self.set_state(start)
        self.goal = np.array([rng.uniform(-1.0, 1.0) * self.params.goal_range, 0.0])
        return self._obs(), {}

    def step(
        self, action: np.ndarray
    ) -> tuple[dict[str, np.ndarray], float, bool, bool, dict[str, Any]]:
        self.data.ctrl[:] = np.clip(np.asarray(action, np.float64).ravel()[:1], -1.0, 1.0)
        mujoco.mj_step(self.model, self.data, nstep=self.params.frame_skip)
        obs = self._obs()
        reward = float(self.compute_reward(obs["achieved_goal"], obs["desired_goal"], None))
        info = {"is_success": float(reward == 0.0), "unsafe": bool(is_unsafe(self.state))}
        # No termination on a fall: with -1 per step, ending early would pay the agent
        # for falling. The episode runs on to its time limit.
        return obs, reward, False, False, info

    def compute_reward(
        self, achieved_goal: np.ndarray, desired_goal: np.ndarray, info: Any
    ) -> np.ndarray:
        """0 where the cart is within tolerance of the goal with the pole up, else -1."""
        p = self.params
        delta = np.abs(np.asarray(achieved_goal) - np.asarray(desired_goal))
        reached = (delta[..., 0] <= p.position_tolerance) & (delta[..., 1] <= p.angle_tolerance)
        return -(~reached).astype(np.float32)


@cache
def register() -> None:
    """Make ``CartPoleGoal-v0`` known to gymnasium (its ``controllers.registry`` entry's
    registration)."""
    if ENV_ID not in gym.registry:
        gym.register(
            id=ENV_ID,
            entry_point="controllers.cartpole:CartPoleGoalEnv",
            max_episode_steps=MAX_EPISODE_STEPS,
        )


# --- the symbolic model -------------------------------------------------------------


def dynamics(p: CartPoleParams = PARAMS) -> Any:
    """Continuous time: casadi ``f(s, force) -> s_dot``, from the Lagrangian of a cart
    with a rigid pole on a frictionless hinge."""
    import casadi as ca

    s = ca.SX.sym("s", 4)
    force = ca.SX.sym("force")
    theta, x_dot, theta_dot = s[1], s[2], s[3]
    m, big_m, length, g = p.pole_mass, p.cart_mass, p.pole_com, p.gravity
    j = p.pole_inertia + m * length**2  # the pole's inertia about the hinge
    sin, cos = ca.sin(theta), ca.cos(theta)
    # (M + m) x'' + m l cos(th) th'' = F + m l sin(th) th'^2
    # m l cos(th) x'' + J th''        = m g l sin(th)
    det = (big_m + m) * j - (m * length * cos) ** 2
    rhs_x = force + m * length * sin * theta_dot**2
    rhs_th = m * g * length * sin
    x_acc = (j * rhs_x - m * length * cos * rhs_th) / det
    th_acc = ((big_m + m) * rhs_th - m * length * cos * rhs_x) / det
    return ca.Function("f", [s, force], [ca.vertcat(x_dot, theta_dot, x_acc, th_acc)])


def discrete_step(p: CartPoleParams = PARAMS) -> Any:
    """One control step: casadi ``F(s, action) -> s_next``, the action in [-1, 1] held
    for ``frame_skip`` RK4 steps of ``timestep``, as MuJoCo integrates it."""
    import casadi as ca

    f = dynamics(p)
    s = ca.SX.sym("s", 4)
    action = ca.SX.sym("a")
    force = p.force_limit * ca.fmin(ca.fmax(action, -1.0), 1.0)
    h = p.timestep
    x = s
    for _ in range(p.frame_skip):
        k1 = f(x, force)
        k2 = f(x + h / 2 * k1, force)
        k3 = f(x + h / 2 * k2, force)
        k4 = f(x + h * k3, force)
        x = x + h / 6 * (k1 + 2 * k2 + 2 * k3 + k4)
    return ca.Function("F", [s, action], [x])


def linearise(p: CartPoleParams = PARAMS) -> tuple[np.ndarray, np.ndarray]:
    """``(A, B)`` of the discrete step at the upright equilibrium, action units."""
    import casadi as ca

    step = discrete_step(p)
    s = ca.SX.sym("s", 4)
    a = ca.SX.sym("a")
    jac = ca.Function("linear", [s, a], [ca.jacobian(step(s, a), s), ca.jacobian(step(s, a), a)])
    big_a, big_b = jac(np.zeros(4), 0.0)
    return np.array(big_a), np.array(big_b)


# --- the guide ----------------------------------------------------------------------

LQR_STATE_WEIGHTS = (1.0, 1.0, 0.1, 0.1)
LQR_ACTION_WEIGHT = 10.0
"""A heavy action weight: the guide moves the cart gently and reaches the goal slowly,
which leaves the learner room to beat it."""


@cache
def lqr_gain(p: CartPoleParams = PARAMS) -> np.ndarray:
    """The discrete LQR gain ``K [1, 4]`` (action = -K (s - s_goal)) from the casadi model."""
    from scipy.linalg import solve_discrete_are

    big_a, big_b = linearise(p)
    q = np.diag(LQR_STATE_WEIGHTS)
    r = np.array([[LQR_ACTION_WEIGHT]])
    x = solve_discrete_are(big_a, big_b, q, r)
    return np.linalg.solve(r + big_b.T @ x @ big_b, big_b.T @ x @ big_a)


GOAL_TO_STATE = np.array([[1.0, 0.0, 0.0, 0.0], [0.0, 1.0, 0.0, 0.0]])
"""The state a goal asks for is ``goal @ GOAL_TO_STATE``: at the goal position, pole up, at rest."""


def lqr_guide(obs: np.ndarray, goal: np.ndarray) -> np.ndarray:
    """The built-in guide: LQR about the goal, saturated at the force limit."""
    error = np.asarray(obs, np.float64) - np.asarray(goal, np.float64) @ GOAL_TO_STATE
    error[:, 1] = wrap_angle(error[:, 1])
    return np.clip(-error @ lqr_gain().T, -1.0, 1.0).astype(np.float32)
