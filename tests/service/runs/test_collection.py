import os
import signal

import numpy as np
import pytest

from agent.config import ExplorationConfig
from agent.learner import Learner
from agent.training import CollectorError
from controllers.tasks import GymTask
from service.runs.collection import LocalCollector, ProcessCollector
from tests.conftest import tiny_config


@pytest.fixture
def policy():
    cfg = tiny_config()
    return Learner(cfg, GymTask(cfg.task).info().shape).snapshot()


def test_process_collector_returns_what_the_local_one_does(policy):
    local = LocalCollector(GymTask("FetchReach-v4"), 3, ExplorationConfig(), test_set_size=2)
    remote = ProcessCollector("FetchReach-v4", 3, ExplorationConfig(), test_set_size=2)
    try:
        pending = remote.submit(policy, 10, 100)
        evaluation = remote.evaluate(policy)  # answered after the collection it queued behind
        episodes = pending.result()
    finally:
        remote.close()
    expected = local.collect(policy, 10, 100)
    assert [e.episode_id for e in episodes] == [10, 11]
    for a, b in zip(episodes, expected, strict=True):
        np.testing.assert_array_equal(a.obs, b.obs)
        np.testing.assert_array_equal(a.actions, b.actions)
    assert [e.success for e in evaluation] == [e.success for e in local.evaluate(policy)]


def test_a_dead_collector_process_is_an_error_not_a_hang(policy):
    remote = ProcessCollector("FetchReach-v4", 0, ExplorationConfig(), timeout_s=30)
    pending = remote.submit(policy, 0, 50_000)
    os.kill(remote._process.pid, signal.SIGKILL)
    with pytest.raises(CollectorError, match="exited"):
        pending.result()
    remote.close()
