"""The Fetch lookups by address change nothing: every observation, reward, success flag
and simulator state is the stock gymnasium-robotics one to the bit, over whole episodes
of every Fetch task, and an environment whose own observation differs keeps its own."""

from __future__ import annotations

import gymnasium as gym
import numpy as np
import pytest

from controllers import fetch_speed
from controllers.registry import register_robotics
from controllers.tasks import make_env

FETCH_TASKS = ("FetchReach-v4", "FetchPush-v4", "FetchSlide-v4", "FetchPickAndPlace-v4")


def _stock(env_id: str) -> gym.Env:
    register_robotics()
    return gym.make(env_id, disable_env_checker=True)


@pytest.mark.parametrize("env_id", FETCH_TASKS)
def test_the_same_episodes_to_the_bit(env_id: str) -> None:
    fast, stock = make_env(env_id), _stock(env_id)
    # The swap happened (the check would otherwise compare the stock env with itself).
    assert fast.unwrapped.generate_mujoco_observations.__name__ == "generate"
    assert stock.unwrapped.generate_mujoco_observations.__name__ == "generate_mujoco_observations"
    rng = np.random.default_rng(7)
    for seed in range(3):
        obs_f, _ = fast.reset(seed=seed)
        obs_s, _ = stock.reset(seed=seed)
        done = False
        while not done:
            for key in obs_s:
                assert obs_f[key].dtype == obs_s[key].dtype
                np.testing.assert_array_equal(obs_f[key], obs_s[key], err_msg=key)
            # The state, and what the next step starts from (the blocked gripper's callback
            # computes positions only, not all of mj_forward).
            for field in ("qpos", "qvel", "qacc_warmstart", "mocap_pos", "mocap_quat", "ctrl"):
                np.testing.assert_array_equal(
                    getattr(fast.unwrapped.data, field),
                    getattr(stock.unwrapped.data, field),
                    err_msg=field,
                )
            # Wide actions, the fingers opening and closing too: contacts, grasps, pushes.
            action = rng.uniform(-1.0, 1.0, 4).astype(np.float32)
            obs_f, r_f, term_f, trunc_f, info_f = fast.step(action)
            obs_s, r_s, term_s, trunc_s, info_s = stock.step(action)
            assert (r_f, term_f, trunc_f, info_f) == (r_s, term_s, trunc_s, info_s)
            done = term_s or trunc_s


def test_an_environment_with_its_own_observation_keeps_it() -> None:
    env = _stock("FetchPush-v4")
    fetch = env.unwrapped
    stock = fetch.generate_mujoco_observations

    def shifted() -> tuple[np.ndarray, ...]:
        grip_pos, *rest = stock()
        return (grip_pos + 1.0, *rest)

    # A gymnasium-robotics whose observation is built otherwise: the check must notice.
    fetch.generate_mujoco_observations = shifted
    with pytest.warns(UserWarning, match="keeping its own"):
        fetch_speed.address_fetch_lookups(env)
    assert fetch.generate_mujoco_observations is shifted
    assert fetch._step_callback.__name__ == "_step_callback"


def test_an_environment_laid_out_otherwise_keeps_its_own_lookups() -> None:
    env = _stock("FetchPush-v4")
    fetch = env.unwrapped
    # Joint names that have no robot joint: the finger addresses cannot be found.
    fetch._model_names = type("Names", (), {"joint_names": ("object0:joint",)})()
    with pytest.warns(UserWarning, match="fewer than two robot joints"):
        fetch_speed.address_fetch_lookups(env)
    assert "generate_mujoco_observations" not in vars(fetch)
    assert "_step_callback" not in vars(fetch)


def test_other_environments_are_left_as_they_are() -> None:
    env = make_env("Pendulum-v1")
    before = dict(vars(env.unwrapped))
    fetch_speed.address_fetch_lookups(env)
    assert vars(env.unwrapped).keys() == before.keys()


def test_one_matrix_to_euler_angles_is_gymnasium_roboticss_to_the_bit() -> None:
    from gymnasium_robotics.utils import rotations

    rng = np.random.default_rng(3)
    quats = rng.standard_normal((20_000, 4))
    quats /= np.linalg.norm(quats, axis=1, keepdims=True)
    mats = list(rotations.quat2mat(quats))
    # At and near gimbal lock (pitch +-90 degrees), where the other branch is taken.
    for pitch in (np.pi / 2, -np.pi / 2, np.pi / 2 - 1e-9, np.pi / 2 - 1e-15):
        for yaw in (0.0, 0.3, -2.0):
            mats.append(rotations.euler2mat(np.array([0.1, pitch, yaw])))
    mats.append(np.eye(3))
    for mat in mats:
        xmat = np.ascontiguousarray(mat, dtype=np.float64).reshape(9)
        stock = rotations.mat2euler(mat)
        fast = fetch_speed.mat2euler_one(xmat)
        assert fast.dtype == stock.dtype and fast.tobytes() == stock.tobytes(), mat
