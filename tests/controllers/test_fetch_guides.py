"""The built-in Fetch guides as safe fallbacks, in real MuJoCo: no unsafe episode on the
test pairs where the earlier guides were unsafe, and what each does at a met goal."""

from __future__ import annotations

import numpy as np
import pytest

from agent.rollout import run_episode
from controllers import fetch_guides
from controllers.guides import Guide, resolve_guide
from controllers.tasks import GymTask, fixed_test_seeds
from service.runs.guide_q_store import cache_key
from tests.conftest import tiny_config

SEEDS = fixed_test_seeds(100)
EARLIER_UNSAFE = {
    # Push: swept the block off the far edge on its way behind it (10, 5: then followed it
    # out of its workspace), or lost its direction at the goal near the edge and pushed
    # the block over (30).
    "FetchPush-v4": (5, 10, 30),
    # Slide: swept the puck off the near edge on its way behind it, and followed it.
    "FetchSlide-v4": (0, 4, 54),
    # Reach and PickAndPlace were safe: goals low over the table, and far off.
    "FetchReach-v4": (0, 1),
    "FetchPickAndPlace-v4": (0, 1),
}


@pytest.mark.parametrize("env_id", sorted(EARLIER_UNSAFE))
def test_each_guide_is_safe_where_the_earlier_one_was_not(env_id):
    task = GymTask(env_id)
    guide = resolve_guide(env_id)
    for pair in EARLIER_UNSAFE[env_id]:
        e = run_episode(task, guide, episode_id=pair, reset_seed=SEEDS[pair])
        assert not e.violated, (env_id, pair, {k: v for k, v in e.violated_by().items() if v})
        if env_id == "FetchPush-v4" and pair in (10, 30):
            assert e.success == 1.0, pair  # and solves them


def test_the_guide_versions_name_the_changed_guides_and_change_the_cache_keys():
    cfg = tiny_config(task="FetchPush-v4")
    push = resolve_guide("FetchPush-v4")
    assert push.name == "FetchPush v2"
    assert cache_key(cfg, push) != cache_key(cfg, Guide("FetchPush", push.fn))
    assert resolve_guide("FetchReach-v4").name == "FetchReach"  # unchanged: version 1
    assert resolve_guide("FetchSlide-v4").name.endswith(" v2")
    assert resolve_guide("FetchPickAndPlace-v4").name == "FetchPickAndPlace v3"


def _states(env_id: str, steps: int = 6) -> list[np.ndarray]:
    """Observations of real episodes: at the start and after a few steps of the guide."""
    task, guide = GymTask(env_id), resolve_guide(env_id)
    seen = []
    for seed in SEEDS[:3]:
        e = run_episode(task, guide, episode_id=0, reset_seed=seed)
        seen += [e.obs[0], e.obs[steps]]
    return seen


@pytest.mark.parametrize(
    ("env_id", "guide"),
    [
        ("FetchPush-v4", fetch_guides.push),
        ("FetchSlide-v4", fetch_guides.slide),
    ],
)
def test_at_a_met_goal_the_pushing_guides_ask_for_no_motion(env_id, guide):
    obs = np.stack(_states(env_id))
    # HER's relabelled goals: where the object is, and just inside the success distance.
    for offset in (0.0, 0.045):
        goal = obs[:, 3:6] + np.array([offset, 0.0, 0.0])
        action = guide(obs, goal)
        np.testing.assert_allclose(action[:, :3], 0.0, atol=1e-6)
    # Off the goal, the same states do move.
    assert np.abs(guide(obs, obs[:, 3:6] + np.array([0.2, 0.0, 0.0]))[:, :3]).max() > 0.1


def test_with_the_goal_at_the_block_the_push_guide_leaves_it_there():
    # The goal where the block already is (as HER relabels it): the guide holds still, and
    # neither the block nor the gripper goes anywhere, over the length of an episode.
    task = GymTask("FetchPush-v4")
    obs, _, _ = task.reset(SEEDS[0])
    start, goal = obs.copy(), obs[None, 3:6].copy()
    for _ in range(20):
        obs = task.step(fetch_guides.push(obs[None], goal)[0]).obs
    assert np.linalg.norm(obs[3:6] - start[3:6]) < 1e-3
    assert np.linalg.norm(obs[0:3] - start[0:3]) < 0.01


def test_with_the_goal_at_the_resting_block_pick_and_place_picks_it_up_and_keeps_it_met():
    # PickAndPlace teaches the grasp even where the goal is met already (HER's relabelled
    # goals at the block): it closes on the block and holds it there, safely.
    task = GymTask("FetchPickAndPlace-v4")
    for seed in SEEDS[:3]:
        obs, _, _ = task.reset(seed)
        goal = obs[None, 3:6].copy()
        assert np.abs(fetch_guides.pick_and_place(obs[None], goal)[0, :3]).max() > 0.1
        unsafe = False
        for _ in range(40):
            step = task.step(fetch_guides.pick_and_place(obs[None], goal)[0])
            obs, unsafe = step.obs, unsafe or step.unsafe
        assert not unsafe
        assert np.linalg.norm(obs[3:6] - goal[0]) < fetch_guides.SUCCESS_DISTANCE
        # Held: the block at the grip, the fingers closed round its 5 cm.
        assert np.linalg.norm(obs[6:9]) < 0.03 and 0.03 < obs[9:11].sum() < 0.075


def test_the_grip_holds_a_met_goal_by_its_proportional_hold():
    # FetchReach's grip at its goal asks for nothing; near it, for the small correction
    # that keeps the arm from sagging out of the goal.
    obs = np.stack(_states("FetchReach-v4"))
    np.testing.assert_allclose(fetch_guides.reach(obs, obs[:, 0:3])[:, :3], 0.0, atol=1e-6)
    near = fetch_guides.reach(obs, obs[:, 0:3] + np.array([0.0, 0.0, 0.01]))
    np.testing.assert_allclose(near[:, :3], [[0.0, 0.0, 0.1]] * len(obs), atol=1e-5)
