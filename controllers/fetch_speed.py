"""The Fetch environments' per-step name lookups done once, when the environment is made.

gymnasium-robotics builds every Fetch observation by name: ``robot_get_obs`` looks up all
fifteen robot joints by name on every step (twice: positions, then velocities) to keep
the two finger joints, and every site is looked up again on every read; each action loops
over the model's actuators and equality constraints to find the mocap's welded body.
``address_fetch_lookups`` swaps three methods of one environment for ones that read the
same arrays at addresses resolved once: the observation (with one matrix's Euler angles
computed without broadcasting), the action, and the finger reset of the tasks with a
blocked gripper (Push, Slide, Reach), which computes positions only.

Nothing else changes: every value is computed by the same operations in the same order,
so observations, rewards and states stay identical to the last bit. That is checked
when the environment is made (the fast observation and action against the stock ones, in
the state the scene is made in) and over whole episodes by
``tests/controllers/test_fetch_speed.py``; where they differ, as with a gymnasium-robotics
that builds its observation otherwise, or names its joints and sites otherwise, the
environment keeps its own methods and a warning says so. ``bench/fetch_step.py`` times a
step against ``mj_step``'s own share.
"""

from __future__ import annotations

import copy
import math
import types
import warnings
from typing import Any

import gymnasium as gym
import mujoco
import numpy as np


def address_fetch_lookups(env: gym.Env) -> None:
    """Give a MuJoCo Fetch environment lookups by address; any other env is left as it is."""
    fetch: Any = env.unwrapped
    if not _is_mujoco_fetch(fetch):
        return
    stock_obs = fetch.generate_mujoco_observations
    try:
        fast_obs = _observations_by_address(fetch)
        fast_callback = _step_callback_by_address(fetch)
        fast_action = _set_action_by_address(fetch)
    except (ValueError, AttributeError) as exc:  # a model or env laid out otherwise
        _keep_stock(fetch, str(exc))
        return
    # The state gymnasium-robotics leaves after making the scene (its arm settled), so that
    # no reset, and no draw from the environment's generator, is spent on the checks.
    if not _same(fast_obs(fetch), stock_obs()):
        _keep_stock(fetch, "the observation by address differs from the environment's own")
        return
    if not _same_action(fetch, fast_action):
        _keep_stock(fetch, "the action by address differs from the environment's own")
        return
    fetch.generate_mujoco_observations = types.MethodType(fast_obs, fetch)
    fetch._step_callback = types.MethodType(fast_callback, fetch)
    fetch._set_action = types.MethodType(fast_action, fetch)


def _same_action(fetch: Any, fast_action: Any) -> bool:
    """The fast action and the stock one, each applied to its own copy of the scene's
    state, leave the same controls and mocap pose, for the gripper open, closed and still."""
    from gymnasium_robotics.envs.fetch.fetch_env import MujocoFetchEnv
    from gymnasium_robotics.utils import mujoco_utils

    if type(fetch)._set_action is not MujocoFetchEnv._set_action:
        return False  # a subclass's own action: not the one this replaces
    base: Any = MujocoFetchEnv.__mro__[1]  # BaseFetchEnv, whose _set_action gives the 9-vector
    stock_set = base._set_action
    for action in ([0.3, -0.7, 0.9, 1.0], [-1.0, 0.2, 0.0, -1.0], [0.0, 0.0, 0.0, 0.0]):
        a = np.asarray(action, np.float32)
        stock, fast = copy.copy(fetch.data), copy.copy(fetch.data)
        full = stock_set(fetch, a)
        mujoco_utils.ctrl_set_action(fetch.model, stock, full)
        mujoco_utils.mocap_set_action(fetch.model, stock, full)
        fast_action(fetch, a, data=fast)
        for field in ("ctrl", "mocap_pos", "mocap_quat", "qpos"):
            x, y = getattr(stock, field), getattr(fast, field)
            if x.dtype != y.dtype or x.tobytes() != y.tobytes():
                return False
    return True


def _keep_stock(fetch: Any, why: str) -> None:
    warnings.warn(f"{type(fetch).__name__}: {why}; keeping its own (slower) lookups", stacklevel=3)


def _is_mujoco_fetch(env: Any) -> bool:
    try:
        from gymnasium_robotics.envs.fetch.fetch_env import MujocoFetchEnv
    except ImportError:
        return False
    return isinstance(env, MujocoFetchEnv)


def _same(a: tuple[np.ndarray, ...], b: tuple[np.ndarray, ...]) -> bool:
    return len(a) == len(b) and all(
        x.shape == y.shape and x.dtype == y.dtype and np.array_equal(x, y)
        for x, y in zip(a, b, strict=True)
    )


def _site(model: mujoco.MjModel, name: str) -> int:
    site = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_SITE, name)
    if site < 0:
        raise ValueError(f"the model has no site '{name}'")
    return site


def _finger_addresses(fetch: Any) -> tuple[np.ndarray, np.ndarray]:
    """The qpos and qvel addresses of the last two robot joints: the fingers, which are all
    of ``robot_get_obs`` that the observation keeps (``robot_qpos[-2:]``)."""
    model = fetch.model
    names = [n for n in fetch._model_names.joint_names if n.startswith("robot")]
    ids = [mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_JOINT, n) for n in names[-2:]]
    if len(ids) != 2:
        raise ValueError("the model has fewer than two robot joints")
    # One-dimensional joints, as the stock lookup asserts for a robot joint.
    kinds = {int(model.jnt_type[i]) for i in ids}
    if not kinds <= {int(mujoco.mjtJoint.mjJNT_HINGE), int(mujoco.mjtJoint.mjJNT_SLIDE)}:
        raise ValueError("the Fetch finger joints are not hinge or slide joints")
    return model.jnt_qposadr[ids].copy(), model.jnt_dofadr[ids].copy()


def _observations_by_address(fetch: Any) -> Any:
    """``MujocoFetchEnv.generate_mujoco_observations`` (gymnasium-robotics 1.4), reading by
    address: the same operations in the same order."""
    model = fetch.model
    grip = _site(model, "robot0:grip")
    obj = _site(model, "object0") if fetch.has_object else -1
    qpos_at, qvel_at = _finger_addresses(fetch)

    def velocity(self: Any, site: int, *, rotational: bool) -> np.ndarray:
        # get_site_jacp / get_site_jacr, then ``@ qvel``: the stock get_site_xvel* reads.
        jacobian = np.zeros((3, self.model.nv))
        if rotational:
            mujoco.mj_jacSite(self.model, self.data, None, jacobian, site)
        else:
            mujoco.mj_jacSite(self.model, self.data, jacobian, None, site)
        return jacobian @ self.data.qvel

    def generate(self: Any) -> tuple[np.ndarray, ...]:
        data = self.data
        grip_pos = data.site_xpos[grip]
        dt = self.n_substeps * self.model.opt.timestep
        grip_velp = velocity(self, grip, rotational=False) * dt
        if self.has_object:
            object_pos = data.site_xpos[obj]
            object_rot = mat2euler_one(data.site_xmat[obj])
            object_velp = velocity(self, obj, rotational=False) * dt
            object_velr = velocity(self, obj, rotational=True) * dt
            object_rel_pos = object_pos - grip_pos
            object_velp -= grip_velp
        else:
            object_pos = object_rot = object_velp = object_velr = object_rel_pos = np.zeros(0)
        gripper_state = data.qpos[qpos_at]
        gripper_vel = data.qvel[qvel_at] * dt
        return (
            grip_pos,
            object_pos,
            object_rel_pos,
            gripper_state,
            object_rot,
            object_velp,
            object_velr,
            grip_velp,
            gripper_vel,
        )

    return generate


def mat2euler_one(xmat: np.ndarray) -> np.ndarray:
    """gymnasium-robotics' ``rotations.mat2euler`` of one matrix (row-major, 9 values): 12
    microseconds there, a third of the observation's own time, for the broadcasting over
    any batch shape. The same products, square root and ``np.arctan2`` on the same float64
    values; the branch its ``np.where`` would keep is chosen first, and one ufunc call
    gives the angles (``tests/controllers/test_fetch_speed.py`` compares it with the stock
    one on random and near-singular matrices, to the bit)."""
    m00, m01, m02, m10, m11, m12, _, _, m22 = xmat.tolist()
    cy = math.sqrt(m22 * m22 + m12 * m12)
    if cy > _EPS4:
        return -np.arctan2((m12, -m02, m01), (m22, cy, m00))
    y, z = np.arctan2((-m02, -m10), (cy, m11))
    return np.array([0.0, -y, -z])


_EPS4 = np.finfo(np.float64).eps * 4.0
"""``rotations._EPS4``: below it the matrix is at gimbal lock."""


ROT_CTRL = np.array([1.0, 0.0, 1.0, 0.0])
"""The end effector's fixed rotation, as a quaternion delta (gymnasium-robotics' ``rot_ctrl``)."""


def _set_action_by_address(fetch: Any) -> Any:
    """``MujocoFetchEnv._set_action`` (the base env's 9-vector, ``ctrl_set_action``,
    ``mocap_set_action``), with the actuators' joints and the mocap's welded body resolved
    once instead of looped over by name on every step: the same float32 scaling and the
    same float64 sums, so controls and mocap pose are the stock ones to the bit."""
    model = fetch.model
    if model.nmocap != 1:
        raise ValueError(f"the Fetch model has {model.nmocap} mocap bodies, not one")
    welds = []
    for eq_type, one, two in zip(model.eq_type, model.eq_obj1id, model.eq_obj2id, strict=True):
        if eq_type != mujoco.mjtEq.mjEQ_WELD:
            continue
        mocap = model.body_mocapid[one]
        welds.append(
            (int(mocap), int(two)) if mocap != -1 else (int(model.body_mocapid[two]), int(one))
        )
    if not welds or any(m == -1 for m, _ in welds):
        raise ValueError("the Fetch model's mocap is not welded to a body")
    # ctrl_set_action: the gripper's two values, to actuator 0 and 1; a position actuator
    # (a bias) gets its joint's position added.
    if model.nu not in (0, 2):
        raise ValueError(f"the Fetch model has {model.nu} actuators, not 0 or 2")
    joints = [
        None
        if model.actuator_biastype[i] == 0
        else int(model.jnt_qposadr[model.actuator_trnid[i, 0]])
        for i in range(model.nu)
    ]

    def set_action(self: Any, action: np.ndarray, data: Any = None) -> None:
        assert action.shape == (4,)
        data = self.data if data is None else data
        pos = (action[:3] * 0.05).astype(np.float64)  # float32 scaling, then the float64 vector
        grip = 0.0 if self.block_gripper else float(action[3])
        for i, joint in enumerate(joints):
            data.ctrl[i] = grip if joint is None else data.qpos[joint] + grip
        for mocap, body in welds:
            data.mocap_pos[mocap] = data.xpos[body]
            data.mocap_quat[mocap] = data.xquat[body]
        data.mocap_pos[:] = data.mocap_pos + pos
        data.mocap_quat[:] = data.mocap_quat + ROT_CTRL

    return set_action


def _step_callback_by_address(fetch: Any) -> Any:
    """``MujocoFetchEnv._step_callback``: with a blocked gripper, both fingers back to 0
    after every step, then the positions computed again for the new finger joints.

    The stock callback runs all of ``mj_forward`` there; what is read before the next
    ``mj_step`` recomputes everything is only positions: the observation (sites' positions
    and frames, their Jacobians) and the mocap's reset to its body (bodies' positions and
    frames). ``mj_kinematics`` and ``mj_comPos`` compute exactly those, by the same code,
    and ``mj_step`` reads nothing that the rest of ``mj_forward`` (collisions, constraint
    forces, accelerations) leaves behind: its warm start is the last step's accelerations,
    which ``mj_forward`` does not write. A third of the callback's time is left (about
    30 of 40 microseconds a step saved on Push); ``tests/controllers/test_fetch_speed.py``
    checks the state, warm start included, to the bit over whole episodes."""
    model = fetch.model
    fingers = ("robot0:l_gripper_finger_joint", "robot0:r_gripper_finger_joint")
    ids = [mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_JOINT, n) for n in fingers]
    if min(ids) < 0:
        raise ValueError("the Fetch model has no finger joints")
    qpos_at = model.jnt_qposadr[ids].copy()

    def step_callback(self: Any) -> None:
        if self.block_gripper:
            self.data.qpos[qpos_at] = 0.0
            mujoco.mj_kinematics(self.model, self.data)
            mujoco.mj_comPos(self.model, self.data)

    return step_callback
