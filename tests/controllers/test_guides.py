import numpy as np
import pytest

from agent.rollout import run_episode
from controllers.guides import GuideError, Proficiency, load_by_path, resolve_guide
from controllers.tasks import GymTask, fixed_test_seeds
from service.runs.guide_eval import evaluate_guide


@pytest.mark.parametrize(
    ("task", "pairs", "low", "high"),
    [
        ("FetchReach-v4", 5, 1.0, 1.0),
        ("FetchPickAndPlace-v4", 10, 0.9, 1.0),  # near perfect, as in the paper
        ("FetchPush-v4", 20, 0.85, 1.0),  # near perfect (0.96 on the 100 pairs)
        ("FetchSlide-v4", 30, 0.15, 0.45),  # poor, at least the paper's 0.21 on the 100
    ],
)
def test_builtin_guides_reach_their_success_rates(task, pairs, low, high):
    report = evaluate_guide(GymTask(task), resolve_guide(task), pairs)
    assert low <= report.success_rate <= high
    assert report.discounted_return <= 0.0
    assert report.unsafe_episodes == 0  # safe fallbacks


def states_and_goals(task_id, n=60):
    """Observations met by the guide itself on a few test pairs, with their goals."""
    task, guide = GymTask(task_id), resolve_guide(task_id)
    obs, goals = [], []
    for seed in fixed_test_seeds(3):
        e = run_episode(task, guide, episode_id=0, reset_seed=seed)
        obs.append(e.obs[:-1])
        goals.append(e.desired_goal)
    return np.concatenate(obs)[:n], np.concatenate(goals)[:n]


@pytest.mark.parametrize("task", ["FetchPickAndPlace-v4", "FetchPush-v4", "FetchSlide-v4"])
def test_guides_are_pure_batched_functions_of_state_and_goal(task):
    guide = resolve_guide(task)
    obs, goal = states_and_goals(task)
    batched = guide.act(obs, goal)
    one_by_one = np.concatenate(
        [guide.act(obs[i : i + 1], goal[i : i + 1]) for i in range(len(obs))]
    )
    np.testing.assert_array_equal(batched, one_by_one)
    np.testing.assert_array_equal(batched, guide.act(obs, goal))
    assert batched.shape == (len(obs), 4) and np.all(np.abs(batched) <= 1.0)


def test_the_action_follows_a_relabelled_goal():
    guide = resolve_guide("FetchPickAndPlace-v4")
    obs, goal = states_and_goals("FetchPickAndPlace-v4")
    # Once the block is held, the guide carries it to whatever goal it is given.
    held = np.flatnonzero(np.linalg.norm(obs[:, 3:6] - obs[:, 0:3], axis=1) < 0.02)[-1:]
    relabelled = obs[held, 3:6] + np.array([[0.0, 0.1, 0.0]])
    original = guide.act(obs[held], goal[held])
    moved = guide.act(obs[held], relabelled)
    assert moved[0, 1] > 0.5  # towards +y, where the new goal is
    assert not np.allclose(original, moved)


def test_proficiency_degrades_but_keeps_the_guide_pure():
    perfect = resolve_guide("FetchPickAndPlace-v4")
    noisy = resolve_guide(
        "FetchPickAndPlace-v4", proficiency=Proficiency(noise_std=0.3, random_prob=0.2)
    )
    obs, goal = states_and_goals("FetchPickAndPlace-v4")
    a, b = noisy.act(obs, goal), noisy.act(obs, goal)
    np.testing.assert_array_equal(a, b)
    diff = np.abs(a - perfect.act(obs, goal))
    assert diff.mean() > 0.05
    assert np.all(np.abs(a) <= 1.0)
    task = GymTask("FetchPickAndPlace-v4")
    worse = Proficiency(noise_std=0.8, random_prob=0.5)
    assert (
        evaluate_guide(task, resolve_guide(task.env_id, proficiency=worse), 10).success_rate < 0.9
    )
    with pytest.raises(GuideError, match="random_prob"):
        Proficiency(random_prob=1.5)


@pytest.mark.parametrize("task", ["FetchReach-v4", "CartPoleGoal-v0"])
def test_the_slow_guide_family_scales_the_guides_action_by_its_gain(task):
    fast = resolve_guide(task)
    obs, goal = states_and_goals(task, n=40)
    for gain in (0.07, 0.2, 0.5):
        slow = resolve_guide(task, proficiency=Proficiency(gain_scale=gain))
        a = fast.act(obs, goal)
        np.testing.assert_allclose(slow.act(obs, goal), np.clip(gain * a, -1.0, 1.0), rtol=1e-6)
        assert np.abs(a).max() > 0.05  # the states are ones where the guide acts


def test_a_slow_reach_guide_solves_fewer_pairs_than_the_full_gain_one():
    task = GymTask("FetchReach-v4")
    full = evaluate_guide(task, resolve_guide(task.env_id), 20).success_rate
    slow = resolve_guide(task.env_id, proficiency=Proficiency(gain_scale=0.05))
    assert full == 1.0 and evaluate_guide(task, slow, 20).success_rate <= 0.5


def test_user_guides_load_by_import_path():
    guide = resolve_guide("FetchReach-v4", "tests.controllers.example_user_guide:straight_to_goal")
    assert evaluate_guide(GymTask("FetchReach-v4"), guide, 3).success_rate == 1.0
    assert callable(load_by_path("tests.controllers.example_user_guide:with_act"))


@pytest.mark.parametrize(
    ("path", "message"),
    [
        ("no_colon", "package.module:name"),
        ("no.such.module:fn", "cannot import guide module"),
        ("tests.controllers.example_user_guide:missing", "has no 'missing'"),
        ("tests.controllers.example_user_guide:not_callable", "neither a function"),
    ],
)
def test_bad_guide_paths_are_named(path, message):
    with pytest.raises(GuideError, match=message):
        load_by_path(path)


def test_a_task_without_a_builtin_guide_says_how_to_name_one():
    with pytest.raises(GuideError, match="--guide package.module:name"):
        resolve_guide("Pendulum-v1")
