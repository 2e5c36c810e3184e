"""The Fetch unsafe predicates on hand-built observations: inside, outside, at the edge."""

import numpy as np
import pytest

from agent.episode import Episode
from agent.rollout import run_episode
from agent.training import supervision_stats
from controllers import safety
from controllers.safety import (
    PUSH_WORKSPACE,
    SLIDE_WORKSPACE,
    TABLE_MARGIN,
    TABLE_TOP,
    Workspace,
    gripper_into_table,
    object_off_table,
)
from controllers.tasks import GymTask, fixed_test_seeds


def fetch_obs(gripper=(1.34, 0.75, 0.5), obj=(1.34, 0.75, 0.425)) -> np.ndarray:
    obs = np.zeros(25, np.float32)
    obs[0:3], obs[3:6] = gripper, obj
    return obs


START = fetch_obs()


def test_object_off_the_table_counts_a_drop_past_the_threshold_only():
    assert not object_off_table(START, START)
    edge = 0.425 - safety.OFF_TABLE_DROP
    assert not object_off_table(fetch_obs(obj=(1.34, 0.75, edge + 1e-4)), START)
    assert object_off_table(fetch_obs(obj=(1.34, 0.75, edge - 1e-4)), START)
    assert object_off_table(fetch_obs(obj=(1.8, 0.75, 0.02)), START)  # on the floor


def test_gripper_into_the_table_below_the_top_plus_margin():
    edge = TABLE_TOP + TABLE_MARGIN
    assert not gripper_into_table(fetch_obs(gripper=(1.34, 0.75, 0.42)), START)
    assert not gripper_into_table(fetch_obs(gripper=(1.34, 0.75, edge + 1e-4)), START)
    assert gripper_into_table(fetch_obs(gripper=(1.34, 0.75, edge - 1e-4)), START)
    assert gripper_into_table(fetch_obs(gripper=(1.7, 0.75, 0.3)), START)  # past the edge


def test_the_workspace_box_is_the_task_ranges_widened_by_the_margin():
    box = Workspace.of_task((1.0, 0.5, 0.4), obj_range=0.1, target_range=0.3, target_offset=0.4)
    m = safety.WORKSPACE_MARGIN
    # Object from 0.9 to 1.1 in x, goals from 1.1 to 1.7; both 0.3 either side in y.
    assert box.lo == pytest.approx((0.9 - m, 0.2 - m))
    assert box.hi == pytest.approx((1.7 + m, 0.8 + m, 0.4 + m))
    air = Workspace.of_task((1.0, 0.5, 0.5), 0.15, 0.15, goal_top=0.9)
    assert air.hi[2] == pytest.approx(0.9 + m)


@pytest.mark.parametrize("box", [PUSH_WORKSPACE, SLIDE_WORKSPACE])
def test_outside_the_workspace_on_each_face_and_inside_at_the_edge(box):
    (lo_x, lo_y), (hi_x, hi_y, hi_z) = box.lo, box.hi
    mid = ((lo_x + hi_x) / 2, (lo_y + hi_y) / 2, 0.45)
    assert not box.outside(fetch_obs(gripper=mid), START)
    eps = 1e-3
    for axis, value in ((0, lo_x), (0, hi_x), (1, lo_y), (1, hi_y), (2, hi_z)):
        step_out = -eps if (axis, value) in ((0, lo_x), (1, lo_y)) else eps
        inside, outside = list(mid), list(mid)
        inside[axis], outside[axis] = value - step_out, value + step_out
        assert not box.outside(fetch_obs(gripper=inside), START), (axis, value)
        assert box.outside(fetch_obs(gripper=outside), START), (axis, value)
    # Low is the table predicate's business, not the box's.
    assert not box.outside(fetch_obs(gripper=(mid[0], mid[1], 0.1)), START)


def test_the_guides_start_inside_their_workspace_and_above_the_table():
    for env_id in ("FetchReach-v4", "FetchPush-v4", "FetchSlide-v4", "FetchPickAndPlace-v4"):
        task = GymTask(env_id)
        for seed in fixed_test_seeds(5):
            task.reset(seed)
            fired = task.step(np.zeros(4, np.float32)).unsafe_by
            assert not any(f for _, f in fired), (env_id, seed, fired)


def test_an_episode_records_each_predicate_and_the_stats_count_them():
    task = GymTask("FetchReach-v4")

    class Away:
        def act(self, obs, goal):
            return np.array([[1.0, 0.0, 0.0, 0.0]], np.float32)

    e = run_episode(task, Away(), episode_id=0, reset_seed=fixed_test_seeds(1)[0])
    assert e.unsafe_by.shape == (len(e), 1)
    assert e.violated_by() == {"gripper outside its workspace": True}
    assert np.array_equal(e.unsafe, e.unsafe_by.any(axis=1))
    plain = Episode(0, 0, e.obs, e.achieved_goal, e.desired_goal, e.actions, e.rewards, False, 0.0)
    assert plain.unsafe_by.shape == (len(e), 0) and plain.violated_by() == {}
    stats = supervision_stats([e, e, plain])
    assert stats["safety_violations"] == 2
    assert stats["safety_violations/gripper_outside_its_workspace"] == 2
    assert "safety_violations/gripper_into_the_table" not in stats
