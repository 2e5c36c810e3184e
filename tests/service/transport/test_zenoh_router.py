"""Learner and worker on different sessions joined by a router (``shepherd router``), as
on several machines: collection works through it and goes on after the router restarts."""

import os
import subprocess
import sys

import pytest

from agent.config import ExplorationConfig
from agent.learner import Learner
from controllers.tasks import GymTask
from service.transport.checks import EpisodeDims
from service.transport.collector import WorkerOptions, ZenohCollector, free_port
from service.transport.worker_pool import PROJECT_ROOT
from tests.conftest import tiny_config

ENV = {**os.environ, "PYTHONPATH": str(PROJECT_ROOT)}


def start_router(endpoint):
    return subprocess.Popen([sys.executable, "-m", "clients.router", "--listen", endpoint], env=ENV)


@pytest.fixture
def router_endpoint():
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    procs = [start_router(endpoint)]
    yield endpoint, procs
    for proc in procs:
        proc.kill()
        proc.wait(timeout=10)


def test_collection_goes_through_a_router_and_survives_its_restart(router_endpoint, tmp_path):
    endpoint, routers = router_endpoint
    cfg = tiny_config()
    shape = GymTask(cfg.task).info().shape
    policy = Learner(cfg, shape).snapshot()
    token_file = tmp_path / "job.token"
    z = ZenohCollector(
        cfg.task,
        3,
        ExplorationConfig(),
        EpisodeDims(shape.obs_dim, shape.goal_dim, shape.act_dim),
        WorkerOptions(connect=(endpoint,), token_file=token_file, timeout_s=60, lease_s=2),
        test_set_size=2,
        work_dir=tmp_path,
    )
    assert z.listen == []  # the learner listens nowhere: everything goes through the router
    worker = subprocess.Popen(
        [
            sys.executable,
            "-m",
            "clients.worker",
            "--connect",
            endpoint,
            "--token-file",
            str(token_file),
            "--worker-id",
            "remote",
            "--lease",
            "2",
        ],
        env=ENV,
    )
    try:
        assert [e.episode_id for e in z.collect(policy, 0, 200)] == [0, 1, 2, 3]
        routers[0].kill()
        routers[0].wait(timeout=10)
        routers.append(start_router(endpoint))
        assert [e.episode_id for e in z.collect(policy, 4, 200)] == [4, 5, 6, 7]
        report = z.report()
    finally:
        z.close()  # sends the job's Stop: the worker ends on its own
        try:
            worker.wait(timeout=30)
        except subprocess.TimeoutExpired:
            worker.kill()
            worker.wait(timeout=10)
    # Losing its token to the restart is no fault of the worker's: it stays trusted.
    assert report.untrusted_workers == []
    assert report.episodes_by_worker == {"remote": 8}
    assert worker.returncode == 0  # ended by the learner's Stop, not killed
