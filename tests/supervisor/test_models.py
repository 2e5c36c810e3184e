"""Model problems by model name; a task names its model in the task registry."""

import pytest

from controllers.registry import TaskFamily, register_task, unregister_task
from supervisor.models import (
    MODEL_PROBLEMS,
    NoModelError,
    cartpole_problem,
    model_problem,
    tasks_with_model,
)


def nothing_to_register() -> None:
    pass


@pytest.fixture
def toy_with_model():
    register_task(TaskFamily("ToyModelled", ("ToyModelled-v0",), nothing_to_register, model="toy"))
    yield "ToyModelled-v0"
    unregister_task("ToyModelled")


def test_the_cartpole_names_its_model():
    assert model_problem("CartPoleGoal-v0").fingerprint == cartpole_problem().fingerprint


def test_a_task_without_a_model_names_those_with_one():
    with pytest.raises(
        NoModelError, match=r"no symbolic model .*tasks with one: CartPoleGoal-v0\)"
    ):
        model_problem("FetchPush-v4")


def test_a_task_finds_its_model_by_name(toy_with_model, monkeypatch):
    with pytest.raises(NoModelError, match="names the model 'toy'"):
        model_problem(toy_with_model)
    assert tasks_with_model() == ["CartPoleGoal-v0"]
    problem = cartpole_problem()
    monkeypatch.setitem(MODEL_PROBLEMS, "toy", lambda: problem)
    assert model_problem(toy_with_model) is problem
    assert tasks_with_model() == ["CartPoleGoal-v0", "ToyModelled-v0"]
