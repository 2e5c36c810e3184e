"""The trainer's own duties around a run: what it leaves behind when it closes."""

from __future__ import annotations

from pathlib import Path

import pytest

from agent.episode import Episode
from agent.policy import PolicySnapshot
from agent.run_dir import RunDirectory
from agent.training import Collector, PendingEpisodes
from service.runs.compose import start_run
from tests.conftest import tiny_config


class CloseFails:
    """The run's own collector, whose close does its work and then raises, as a collector
    whose child process or workers die while it shuts them down does."""

    def __init__(self, inner: Collector) -> None:
        self.inner = inner
        self.closed = False

    def submit(
        self, policy: PolicySnapshot, first_episode_id: int, min_steps: int
    ) -> PendingEpisodes:
        return self.inner.submit(policy, first_episode_id, min_steps)

    def evaluate(self, policy: PolicySnapshot, unsupervised: bool = False) -> list[Episode]:
        return self.inner.evaluate(policy, unsupervised)

    def close(self) -> None:
        self.inner.close()
        self.closed = True
        raise RuntimeError("collector close failed")


def test_a_failing_collector_close_propagates_and_still_releases_the_run(tmp_path: Path) -> None:
    cfg = tiny_config(steps=100)
    trainer, _ = start_run(tmp_path / "run", cfg)
    collector = CloseFails(trainer.collector)
    trainer.collector = collector
    trainer.train()
    with pytest.raises(RuntimeError, match="collector close failed"):
        trainer.close()
    assert collector.closed
    # The lock is gone: the directory can be held again, and a second trainer resumes it.
    other = RunDirectory.open(tmp_path / "run")
    other.hold()
    other.release()
    second, resumed = start_run(tmp_path / "run", resume=True)
    try:
        assert resumed and second.counters.env_steps == 100
    finally:
        second.close()
