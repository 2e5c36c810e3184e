"""The task registry: one entry per family, keyed by the env id without its version."""

import pytest

from controllers import cartpole, fetch_guides
from controllers.guides import builtin_guide_name
from controllers.registry import (
    TaskFamily,
    family_of,
    register_task,
    task_families,
    task_family,
    unregister_task,
    unsafe_predicates,
)
from controllers.safety import object_off_table


def nothing_to_register() -> None:
    pass


def test_a_family_is_the_env_id_without_its_version():
    assert family_of("FetchPush-v4") == "FetchPush" == builtin_guide_name("FetchPush-v4")
    assert family_of("CartPoleGoal-v0") == "CartPoleGoal"
    # Every version of a family shares its entry; a differently named task does not.
    assert task_family("FetchPush-v1") is task_family("FetchPush-v4")
    assert task_family("FetchPushDense-v4") is None


def test_the_built_in_tasks():
    # Built in: registered by the controllers package (a test module may add its own).
    families = {
        t.family: t for t in task_families() if t.register_envs.__module__.startswith("controllers")
    }
    assert sorted(families) == [
        "CartPoleGoal",
        "FetchPickAndPlace",
        "FetchPush",
        "FetchReach",
        "FetchSlide",
    ]
    assert families["FetchPush"].guide is fetch_guides.push
    assert families["CartPoleGoal"].guide is cartpole.lqr_guide
    assert families["CartPoleGoal"].env_ids == (cartpole.ENV_ID,)
    assert {name: t.model for name, t in families.items() if t.model} == {
        "CartPoleGoal": "cartpole"
    }


def test_fetch_tasks_have_their_predicates_and_others_none():
    gripper = ["gripper outside its workspace", "gripper into the table"]
    for task in ("FetchPush-v4", "FetchSlide-v4", "FetchPickAndPlace-v4"):
        predicates = unsafe_predicates(task)
        assert list(predicates) == ["object off the table", *gripper]
        assert predicates["object off the table"] is object_off_table
    # FetchReach moves no object, and asks for goals below the table top: its workspace only.
    assert list(unsafe_predicates("FetchReach-v4")) == ["gripper outside its workspace"]
    # CartPoleGoal reports its own unsafe set.
    for task in ("CartPoleGoal-v0", "Pendulum-v1"):
        assert not unsafe_predicates(task)
    with pytest.raises(TypeError):
        unsafe_predicates("FetchPush-v4")["more"] = object_off_table  # type: ignore[index]


def test_an_entry_is_registered_once_and_keyed_by_its_family():
    entry = TaskFamily("ToyRegistry", ("ToyRegistry-v0",), nothing_to_register)
    register_task(entry)
    try:
        assert task_family("ToyRegistry-v3") is entry
        with pytest.raises(ValueError, match="already registered"):
            register_task(entry)
    finally:
        unregister_task("ToyRegistry")
    assert task_family("ToyRegistry-v0") is None


@pytest.mark.parametrize("env_ids", [(), ("Other-v0",), ("ToyRegistry-v0", "Toy-v0")])
def test_an_entry_needs_ids_of_its_own_family(env_ids):
    with pytest.raises(ValueError, match="needs env ids of its own family"):
        TaskFamily("ToyRegistry", env_ids, nothing_to_register)
