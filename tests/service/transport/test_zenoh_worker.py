"""Workers on their own: one waits for a learner that is not up yet, one reports an
assignment it cannot run, and a peer that takes work but never answers is dropped."""

import os
import subprocess
import sys
import time

import pytest

from agent.config import ExplorationConfig
from agent.learner import Learner
from agent.training import CollectorError
from controllers.tasks import GymTask
from service.transport.checks import EpisodeDims
from service.transport.collector import WorkerOptions, ZenohCollector, free_port
from service.transport.keys import JobToken
from service.transport.worker_pool import PROJECT_ROOT
from tests.conftest import tiny_config

ENV = {**os.environ, "PYTHONPATH": str(PROJECT_ROOT)}


def test_a_worker_started_before_its_learner_waits_for_it(tmp_path):
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    token_file = JobToken.new().write(tmp_path / "job.token")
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
            "early",
        ],
        env=ENV,
    )
    try:
        cfg = tiny_config()
        shape = GymTask(cfg.task).info().shape
        z = ZenohCollector(
            cfg.task,
            3,
            ExplorationConfig(),
            EpisodeDims(shape.obs_dim, shape.goal_dim, shape.act_dim),
            WorkerOptions(listen=(endpoint,), token_file=token_file, timeout_s=60),
            test_set_size=2,
            work_dir=tmp_path,
        )
        try:
            episodes = z.evaluate(Learner(cfg, shape).snapshot())
        finally:
            z.close()
        assert [e.episode_id for e in episodes] == [-1, -2]
        assert worker.wait(timeout=10) == 0  # it ends with the job
    finally:
        worker.kill()
        worker.wait(timeout=10)


def test_an_assignment_the_worker_cannot_run_fails_the_request_at_once(tmp_path):
    cfg = tiny_config()
    shape = GymTask(cfg.task).info().shape
    # The learner's side knows the task; this worker's does not (say, a missing package).
    z = ZenohCollector(
        "NoSuchTask-v0",
        3,
        ExplorationConfig(),
        EpisodeDims(shape.obs_dim, shape.goal_dim, shape.act_dim),
        WorkerOptions(local=1, timeout_s=60),
        test_set_size=2,
        work_dir=tmp_path,
    )
    try:
        with pytest.raises(CollectorError, match="could not run its episodes: UnknownTaskError"):
            z.evaluate(Learner(cfg, shape).snapshot())
        assert len(z.report().live_workers) == 1  # the worker itself goes on
    finally:
        z.close()


def test_a_worker_that_heartbeats_but_never_answers_is_dropped_and_its_work_reassigned(tmp_path):
    """A peer holding the secret, with a token and heartbeats, that never returns an
    episode (hung, or buggy): it would stall the round forever without the stall limit."""
    import threading

    import zenoh

    from service.transport.keys import zenoh_config
    from service.transport.messages import Heartbeat
    from service.transport.wire import encode

    cfg = tiny_config()
    shape = GymTask(cfg.task).info().shape
    z = ZenohCollector(
        cfg.task,
        3,
        ExplorationConfig(),
        EpisodeDims(shape.obs_dim, shape.goal_dim, shape.act_dim),
        WorkerOptions(local=1, timeout_s=60, stall_s=3.0),
        work_dir=tmp_path,
    )
    stop = threading.Event()
    keys, secret, job = z.keys, z.token.secret, z.token.job
    with zenoh.open(zenoh_config("client", connect=[z.listen[0]])) as session:
        token = session.liveliness().declare_token(keys.alive("mute"))
        key = keys.from_worker("mute")

        def beat():
            while not stop.wait(0.25):
                session.put(key, encode(key, secret, job, Heartbeat("mute", 0)))

        beats = threading.Thread(target=beat, daemon=True)
        beats.start()
        try:
            deadline = time.monotonic() + 30
            while "mute" not in z.report().live_workers:
                assert time.monotonic() < deadline
                time.sleep(0.05)
            episodes = z.collect(Learner(cfg, shape).snapshot(), 0, 400)
            report = z.report()
        finally:
            stop.set()
            beats.join(timeout=5)
            token.undeclare()
            z.close()
    assert [e.episode_id for e in episodes] == list(range(8))
    assert "no episode for" in report.lost_workers["mute"]
    assert report.untrusted_workers == ["mute"]


LEARNER = """
import sys
from agent.config import ExplorationConfig
from service.transport.checks import EpisodeDims
from service.transport.collector import WorkerOptions, ZenohCollector
z = ZenohCollector("FetchReach-v4", 0, ExplorationConfig(), EpisodeDims(10, 3, 4),
                   WorkerOptions(local=1), work_dir=__import__("pathlib").Path(sys.argv[1]))
print(*z.worker_pids().values(), flush=True)
__import__("time").sleep(120)
"""


def test_local_workers_end_when_their_learner_is_killed(tmp_path):
    learner = subprocess.Popen(
        [sys.executable, "-c", LEARNER, str(tmp_path)], env=ENV, stdout=subprocess.PIPE, text=True
    )
    try:
        assert learner.stdout is not None
        (pid,) = [int(p) for p in learner.stdout.readline().split()]
        learner.kill()
        learner.wait(timeout=10)
        deadline = time.monotonic() + 10
        while os.path.exists(f"/proc/{pid}") and "Z" not in _state(pid):
            assert time.monotonic() < deadline, "the orphaned worker kept running"
            time.sleep(0.1)
    finally:
        learner.kill()
        learner.wait(timeout=10)


def _state(pid):
    try:
        with open(f"/proc/{pid}/stat") as f:
            return f.read().split(")")[-1].split()[0]
    except FileNotFoundError:
        return "gone"


def test_a_worker_started_with_a_long_lease_heartbeats_at_the_learners_pace(tmp_path):
    """A worker's --lease of 60 s would mean a heartbeat every 15 s; the learner's 1 s lease
    travels with its work, so the worker is not dropped while it runs."""
    cfg = tiny_config()
    shape = GymTask(cfg.task).info().shape
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    token_file = JobToken.new().write(tmp_path / "job.token")
    z = ZenohCollector(
        cfg.task,
        3,
        ExplorationConfig(),
        EpisodeDims(shape.obs_dim, shape.goal_dim, shape.act_dim),
        WorkerOptions(listen=(endpoint,), token_file=token_file, timeout_s=60, lease_s=1.0),
        work_dir=tmp_path,
    )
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
            "slowbeat",
            "--lease",
            "60",
        ],
        env=ENV,
    )
    beats = []
    try:
        policy = Learner(cfg, shape).snapshot()
        assert [e.episode_id for e in z.collect(policy, 0, 200)] == [0, 1, 2, 3]
        # Idle now: count its frames (heartbeats only) for two seconds.
        sub = z.link.session.declare_subscriber(z.keys.from_worker("slowbeat"), beats.append)
        time.sleep(2.0)
        sub.undeclare()
        report = z.report()
    finally:
        z.close()
        worker.wait(timeout=10)
    assert len(beats) >= 5  # every 0.25 s, not every 15 s
    assert report.lost_workers == {}


def test_an_episode_sent_twice_is_stored_once(tmp_path):
    """A real worker whose every episode arrives twice (a retrying link, say): the learner
    keeps the first of each id and counts the second as a duplicate."""
    import queue
    import threading

    import zenoh

    from clients.worker import Worker, _beat
    from service.transport.keys import zenoh_config
    from service.transport.messages import EpisodeResult

    class SendsTwice(Worker):
        def send(self, message):
            super().send(message)
            if isinstance(message, EpisodeResult):
                super().send(message)

    cfg = tiny_config()
    shape = GymTask(cfg.task).info().shape
    z = ZenohCollector(
        cfg.task,
        3,
        ExplorationConfig(),
        EpisodeDims(shape.obs_dim, shape.goal_dim, shape.act_dim),
        WorkerOptions(timeout_s=60),
        work_dir=tmp_path,
    )
    stop = threading.Event()
    with zenoh.open(zenoh_config("client", connect=z.listen)) as session:
        worker = SendsTwice(session, z.token, "twice")
        sub = session.declare_subscriber(z.keys.work("twice"), worker.on_sample)
        token = session.liveliness().declare_token(z.keys.alive("twice"))
        worker.tasks[cfg.task] = GymTask(cfg.task)
        worker.heartbeat()
        beats = threading.Thread(target=_beat, args=(worker, stop), daemon=True)
        beats.start()

        def serve():
            while not stop.is_set():
                try:
                    message = worker.receive(*worker.inbox.get(timeout=0.1))
                except queue.Empty:
                    continue
                worker.run(message, stop)

        thread = threading.Thread(target=serve, daemon=True)
        thread.start()
        try:
            episodes = z.collect(Learner(cfg, shape).snapshot(), 0, 300)
            time.sleep(0.5)  # let the last copies arrive
            report = z.report()
        finally:
            stop.set()
            thread.join(timeout=10)
            beats.join(timeout=10)
            token.undeclare()
            sub.undeclare()
            z.close()
    assert [e.episode_id for e in episodes] == list(range(6))
    assert report.episodes_by_worker == {"twice": 6}
    assert sum(report.discarded.values()) == 6  # duplicates, or copies after the round


def test_a_worker_whose_learner_vanishes_without_a_stop_ends_by_itself(tmp_path):
    """A learner killed before its Stop (or a Stop lost in a router's restart) must not
    leave a remote worker serving a finished job for ever: the learner's liveliness token
    goes, and the worker ends LEARNER_GRACE_LEASES leases later (2 s at a 0.5 s lease)."""
    import zenoh

    from service.transport.keys import JobKeys, zenoh_config

    endpoint = f"tcp/127.0.0.1:{free_port()}"
    token = JobToken.new()
    token_file = token.write(tmp_path / "job.token")
    keys = JobKeys(token.job)
    learner = zenoh.open(zenoh_config("peer", listen=[endpoint], lease_s=0.5))
    try:
        present = learner.liveliness().declare_token(keys.learner)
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
                "w1",
                "--lease",
                "0.5",
            ],
            env=ENV,
        )
        try:
            deadline = time.monotonic() + 60
            while not list(learner.liveliness().get(keys.alive("w1"), timeout=1.0)):
                assert time.monotonic() < deadline, "the worker never came up"
                time.sleep(0.2)
            time.sleep(3.0)  # past the grace: while the learner's token is there, it stays
            assert worker.poll() is None
            present.undeclare()  # the learner goes without a word
            assert worker.wait(timeout=30) == 0
        finally:
            worker.kill()
            worker.wait(timeout=10)
    finally:
        learner.close()
