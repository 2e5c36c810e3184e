"""ZenohCollector with real worker processes on loopback and real MuJoCo: the episodes of
local collection, and bad worker settings on the command line."""

import numpy as np
import pytest

from agent.config import ExplorationConfig
from agent.learner import Learner
from controllers.tasks import GymTask
from service.runs.collection import LocalCollector
from service.transport.checks import EpisodeDims
from service.transport.collector import WorkerOptions, ZenohCollector
from tests.conftest import tiny_config

TASK = "FetchReach-v4"


@pytest.fixture(scope="module")
def shape():
    return GymTask(TASK).info().shape


@pytest.fixture(scope="module")
def policy(shape):
    return Learner(tiny_config(), shape).snapshot()


def collector(shape, tmp_path, **options):
    return ZenohCollector(
        TASK,
        3,
        ExplorationConfig(),
        EpisodeDims(shape.obs_dim, shape.goal_dim, shape.act_dim),
        WorkerOptions(**{"local": 2, "timeout_s": 60, **options}),
        test_set_size=4,
        episode_steps_hint=50,
        work_dir=tmp_path,
    )


def assert_same(got, expected):
    assert [e.episode_id for e in got] == [e.episode_id for e in expected]
    for a, b in zip(got, expected, strict=True):
        np.testing.assert_array_equal(a.obs, b.obs)
        np.testing.assert_array_equal(a.actions, b.actions)
        np.testing.assert_array_equal(a.rewards, b.rewards)
        # The unsafe predicates by name travel as any Episode field does.
        np.testing.assert_array_equal(a.unsafe_by, b.unsafe_by)
        assert a.unsafe_names == b.unsafe_names and a.unsafe_by.shape[1] == 1
        assert a.policy_version == b.policy_version and a.success == b.success


def test_workers_return_exactly_what_local_collection_does(shape, policy, tmp_path):
    local = LocalCollector(GymTask(TASK), 3, ExplorationConfig(), test_set_size=4)
    z = collector(shape, tmp_path)
    try:
        assert len(z.report().live_workers) == 2
        pending = z.submit(policy, 10, 300)
        evaluation = z.evaluate(policy)  # asked while the round is still running
        episodes = pending.result()
        report = z.report()
    finally:
        z.close()
    assert_same(episodes, local.collect(policy, 10, 300))
    assert [e.episode_id for e in episodes] == list(range(10, 16))
    assert_same(evaluation, local.evaluate(policy))
    # Both workers took a share (a faster one takes more), and each episode came once.
    shares = report.episodes_by_worker.values()
    assert len(shares) == 2 and min(shares) >= 2 and sum(shares) == 6 + 4
    assert report.rejected == {} and report.lost_workers == {}
    # Local workers exit when the job ends.
    assert z.worker_pids() == {}


@pytest.mark.parametrize(
    "argv, message",
    [
        (["--connect", "localhost", "--token-file", "x"], "is not of the form tcp/HOST:PORT"),
        (["--connect", "tcp/127.0.0.1:7447", "--token-file", "{tmp}/no"], "cannot read token file"),
        (
            ["--connect", "tcp/127.0.0.1:7447", "--token-file", "{tmp}/bad.token"],
            "is not a Shepherd job token",
        ),
        (
            [
                "--connect",
                "tcp/127.0.0.1:7447",
                "--token-file",
                "{tmp}/job.token",
                "--worker-id",
                "a/b",
            ],
            "--worker-id 'a/b' must be",
        ),
    ],
)
def test_shepherd_worker_names_bad_input_in_one_line(tmp_path, capsys, argv, message):
    from clients.cli import main
    from service.transport.keys import JobToken

    (tmp_path / "bad.token").write_text("{}")
    JobToken.new().write(tmp_path / "job.token")
    assert main(["worker", *(a.format(tmp=tmp_path) for a in argv)]) == 2
    lines = capsys.readouterr().err.strip().splitlines()
    assert len(lines) == 1 and message in lines[0], lines


@pytest.mark.parametrize(
    "argv, message",
    [
        (["--workers", "-1"], "--workers must be 0 or more"),
        (["--workers", "1", "--listen", "127.0.0.1:7447"], "is not of the form tcp/HOST:PORT"),
        (["--workers", "1", "--worker-lease", "0"], "--worker-lease must be positive"),
    ],
)
def test_shepherd_train_names_bad_worker_flags_in_one_line(tmp_path, capsys, argv, message):
    from clients.cli import main

    assert main(["train", "--run-dir", str(tmp_path / "run"), *argv]) == 2
    lines = capsys.readouterr().err.strip().splitlines()
    assert len(lines) == 1 and message in lines[0], lines
    assert not (tmp_path / "run").exists()


def test_a_listen_endpoint_in_use_is_one_clear_line(tmp_path, capsys):
    import socket

    from clients.cli import main

    with socket.socket() as busy:
        busy.bind(("127.0.0.1", 0))
        busy.listen()
        port = busy.getsockname()[1]
        argv = [
            "train",
            "--run-dir",
            str(tmp_path / "run"),
            "--set",
            "td3.hidden=[32,32]",
            "--listen",
            f"tcp/127.0.0.1:{port}",
            "--no-progress",
        ]
        assert main(argv) == 2
    lines = capsys.readouterr().err.strip().splitlines()
    assert (
        len(lines) == 1
        and f"cannot open the workers' Zenoh session on tcp/127.0.0.1:{port}" in lines[0]
    )
