"""Faults with real processes: a worker killed or stopped mid-round, and rogue publishers
on the job's keys. The round completes, no episode is lost or stored twice, nothing from
a rogue is stored, and what was refused is counted."""

import os
import signal
import subprocess
import sys
import textwrap
import time

import numpy as np
import pytest

from agent.config import ExplorationConfig
from agent.learner import Learner
from controllers.tasks import GymTask
from service.runs.collection import LocalCollector
from service.transport.checks import EpisodeDims
from service.transport.collector import WorkerOptions, ZenohCollector
from service.transport.worker_pool import PROJECT_ROOT
from tests.conftest import tiny_config

TASK = "FetchReach-v4"
ROUND = 1000  # 20 episodes of 50 steps: long enough to interrupt


@pytest.fixture(scope="module")
def shape():
    return GymTask(TASK).info().shape


@pytest.fixture(scope="module")
def policy(shape):
    return Learner(tiny_config(), shape).snapshot()


@pytest.fixture(scope="module")
def expected(policy):
    """What local collection returns for the round: the reference for every fault."""
    return LocalCollector(GymTask(TASK), 3, ExplorationConfig()).collect(policy, 0, ROUND)


def collector(shape, tmp_path, **options):
    return ZenohCollector(
        TASK,
        3,
        ExplorationConfig(),
        EpisodeDims(shape.obs_dim, shape.goal_dim, shape.act_dim),
        WorkerOptions(**{"local": 2, "timeout_s": 60, **options}),
        work_dir=tmp_path,
    )


def assert_whole_round(episodes, expected):
    ids = [e.episode_id for e in episodes]
    assert ids == list(range(len(expected))) and len(set(ids)) == len(ids)
    for a, b in zip(episodes, expected, strict=True):
        np.testing.assert_array_equal(a.obs, b.obs)
        np.testing.assert_array_equal(a.actions, b.actions)


def wait_until(condition, timeout_s=30.0):
    deadline = time.monotonic() + timeout_s
    while not condition():
        assert time.monotonic() < deadline, "timed out"
        time.sleep(0.05)


def delivered(z, worker_id):
    return z.report().episodes_by_worker.get(worker_id, 0)


def test_a_worker_killed_mid_round_loses_nothing_and_training_goes_on(
    shape, policy, expected, tmp_path
):
    z = collector(shape, tmp_path)
    try:
        victim, pid = sorted(z.worker_pids().items())[0]
        pending = z.submit(policy, 0, ROUND)
        wait_until(lambda: delivered(z, victim) >= 2)
        os.kill(pid, signal.SIGKILL)
        episodes = pending.result()
        report = z.report()
        assert victim in report.lost_workers
        assert_whole_round(episodes, expected)
        # The next round runs on the survivor and the worker started in the victim's place.
        wait_until(lambda: len(z.report().live_workers) == 2)
        assert victim not in z.report().live_workers
        assert [e.episode_id for e in z.collect(policy, 20, 200)] == [20, 21, 22, 23]
    finally:
        z.close()


def start_worker(z, worker_id, lease_s):
    env = {**os.environ, "PYTHONPATH": str(PROJECT_ROOT)}
    command = [
        sys.executable,
        "-m",
        "clients.worker",
        "--connect",
        z.listen[0],
        "--token-file",
        str(z.token_file),
        "--worker-id",
        worker_id,
        "--lease",
        str(lease_s),
    ]
    return subprocess.Popen(command, env=env, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)


def test_a_stopped_worker_is_lost_within_its_lease_and_not_trusted_when_it_wakes(
    shape, policy, expected, tmp_path
):
    lease = 1.5
    z = collector(shape, tmp_path, local=1, lease_s=lease)
    other = start_worker(z, "sleeper", lease)  # not the collector's child: it survives the loss
    try:
        wait_until(lambda: "sleeper" in z.report().live_workers)
        pending = z.submit(policy, 0, ROUND)
        wait_until(lambda: delivered(z, "sleeper") >= 2)
        other.send_signal(signal.SIGSTOP)
        stopped = time.monotonic()
        wait_until(lambda: "sleeper" in z.report().lost_workers)
        detected = time.monotonic() - stopped
        assert_whole_round(pending.result(), expected)
        assert detected < lease + 1.5, detected
        done_before = delivered(z, "sleeper")
        other.send_signal(signal.SIGCONT)
        # It wakes with stale work and heartbeats: all refused, none stored.
        wait_until(lambda: z.report().rejected.get("lost", 0) >= 1, timeout_s=20)
        assert [e.episode_id for e in z.collect(policy, 20, 200)] == [20, 21, 22, 23]
        assert delivered(z, "sleeper") == done_before
        assert "sleeper" not in z.report().live_workers
        assert z.report().untrusted_workers == ["sleeper"]
    finally:
        other.send_signal(signal.SIGCONT)
        other.terminate()
        other.wait(timeout=10)
        z.close()


ROGUE = textwrap.dedent(
    """
    import sys, time
    import numpy as np
    import zenoh
    from agent.episode import Episode
    from service.transport.keys import JobKeys, zenoh_config
    from service.transport.messages import EpisodeResult, Heartbeat
    from service.transport.wire import encode

    endpoint, job = sys.argv[1], sys.argv[2]
    keys = JobKeys(job)
    key = keys.from_worker("rogue")
    wrong = b"not the job's secret, not at all"
    episode = Episode(0, 0, np.zeros((51, 10), np.float32), np.zeros((51, 3), np.float32),
                      np.zeros((50, 3), np.float32), np.zeros((50, 4), np.float32),
                      np.zeros(50, np.float32), False, 1.0)
    with zenoh.open(zenoh_config("client", connect=[endpoint])) as session:
        token = session.liveliness().declare_token(keys.alive("rogue"))
        for i in range(10**6):
            session.put(key, b"garbage" * (i % 50))
            session.put(key, encode(key, wrong, job, EpisodeResult("rogue", 1, episode)))
            session.put(key, encode(key, wrong, job, Heartbeat("rogue", 0)))
            if i == 0:
                print("flooding", flush=True)
            time.sleep(0.02)
    """
)


def test_rogue_publishers_are_counted_and_nothing_of_theirs_is_stored(
    shape, policy, expected, tmp_path
):
    z = collector(shape, tmp_path)
    env = {**os.environ, "PYTHONPATH": str(PROJECT_ROOT)}
    rogue = subprocess.Popen(
        [sys.executable, "-c", ROGUE, z.listen[0], z.token.job],
        env=env,
        stdout=subprocess.PIPE,
        text=True,
    )
    try:
        assert rogue.stdout is not None and rogue.stdout.readline().strip() == "flooding"
        episodes = z.collect(policy, 0, ROUND)  # while the flood goes on
        report = z.report()
    finally:
        rogue.kill()
        rogue.wait(timeout=10)
        z.close()
    assert_whole_round(episodes, expected)
    assert report.rejected.get("malformed", 0) >= 5
    assert report.rejected.get("auth", 0) >= 10
    assert "rogue" not in report.live_workers
    assert "rogue" not in report.episodes_by_worker
    assert sum(report.episodes_by_worker.values()) == len(expected)
