"""Collectors: who runs the episode loop for the learner.

``LocalCollector`` runs it in this process. ``ProcessCollector`` runs it in a child
process, so that collecting the next round can overlap with training on another core.
``ZenohCollector`` (service/transport) offers the same verbs on simulator workers over
Zenoh, so the training loop cannot tell them apart.
"""

from __future__ import annotations

import contextlib
import multiprocessing as mp
import time
from dataclasses import dataclass, field
from typing import Any

from agent.config import ExplorationConfig
from agent.episode import Episode
from agent.policy import PolicySnapshot, VersionedActor
from agent.rollout import episode_seeds, run_episode
from agent.training import CollectorError
from controllers.protocols import Supervisor
from controllers.tasks import GymTask, fixed_test_seeds


@dataclass
class Done:
    """A request whose episodes are already here."""

    episodes: list[Episode]

    def result(self) -> list[Episode]:
        return self.episodes


class LocalCollector:
    def __init__(
        self,
        task: GymTask,
        run_seed: int,
        exploration: ExplorationConfig,
        test_set_size: int = 100,
        supervisor: Supervisor | None = None,
        supervise_evaluation: bool = True,
    ) -> None:
        self.task = task
        self.run_seed = run_seed
        self.exploration = exploration
        self.test_seeds = fixed_test_seeds(test_set_size)
        self.supervisor = supervisor
        self.eval_supervisor = supervisor if supervise_evaluation else None

    def submit(self, policy: PolicySnapshot, first_episode_id: int, min_steps: int) -> Done:
        return Done(self.collect(policy, first_episode_id, min_steps))

    def collect(
        self, policy: PolicySnapshot, first_episode_id: int, min_steps: int
    ) -> list[Episode]:
        episodes: list[Episode] = []
        steps = 0
        while steps < min_steps:
            episode_id = first_episode_id + len(episodes)
            reset_seed, rng = episode_seeds(self.run_seed, episode_id)
            episode = run_episode(
                self.task,
                policy,
                episode_id=episode_id,
                reset_seed=reset_seed,
                policy_version=policy.version,
                exploration=self.exploration,
                rng=rng,
                supervisor=self.supervisor,
            )
            episodes.append(episode)
            steps += len(episode)
        return episodes

    def evaluate(self, policy: VersionedActor, unsupervised: bool = False) -> list[Episode]:
        # Any actor with a version: ``shepherd eval`` runs an exported ONNX policy here too.
        supervisor = None if unsupervised else self.eval_supervisor
        return [
            run_episode(
                self.task,
                policy,
                episode_id=-1 - i,
                reset_seed=seed,
                policy_version=policy.version,
                supervisor=supervisor,
            )
            for i, seed in enumerate(self.test_seeds)
        ]

    def close(self) -> None:
        pass


def _serve(
    conn: Any,
    env_id: str,
    run_seed: int,
    exploration: dict,
    test_set_size: int,
    supervisor: Supervisor | None = None,
    supervise_evaluation: bool = True,
) -> None:
    """The child's loop: one request at a time until told to stop or the parent goes."""
    local = LocalCollector(
        GymTask(env_id),
        run_seed,
        ExplorationConfig(**exploration),
        test_set_size,
        supervisor,
        supervise_evaluation,
    )
    while True:
        try:
            request = conn.recv()
        except (EOFError, OSError):
            return
        if request is None:
            return
        request_id, verb, args = request
        try:
            conn.send((request_id, getattr(local, verb)(*args), None))
        except Exception as exc:  # reported to the parent, which raises it
            conn.send((request_id, None, f"{type(exc).__name__}: {exc}"))


@dataclass
class Pending:
    """A request the child is still working on."""

    collector: ProcessCollector
    request_id: int
    timeout_s: float
    _episodes: list[Episode] | None = field(default=None, repr=False)

    def result(self) -> list[Episode]:
        if self._episodes is None:
            self._episodes = self.collector.wait(self.request_id, self.timeout_s)
        return self._episodes


class ProcessCollector:
    """``LocalCollector`` in a child process; requests are answered in order."""

    def __init__(
        self,
        env_id: str,
        run_seed: int,
        exploration: ExplorationConfig,
        test_set_size: int = 100,
        timeout_s: float = 600.0,
        supervisor: Supervisor | None = None,
        supervise_evaluation: bool = True,
    ) -> None:
        # spawn, not fork: a forked child of a process that has run torch can deadlock.
        context = mp.get_context("spawn")
        self._conn, child_conn = context.Pipe()
        self._process = context.Process(
            target=_serve,
            # The supervisor travels by pickle: its estimate is arrays, its guide a
            # module-level function.
            args=(
                child_conn,
                env_id,
                run_seed,
                exploration.model_dump(),
                test_set_size,
                supervisor,
                supervise_evaluation,
            ),
            daemon=True,
            name=f"collector-{env_id}",
        )
        self._process.start()
        child_conn.close()
        self.timeout_s = timeout_s
        self._next_id = 0
        self._arrived: dict[int, list[Episode]] = {}

    def _send(self, verb: str, *args: Any) -> int:
        request_id = self._next_id
        self._next_id += 1
        self._conn.send((request_id, verb, args))
        return request_id

    def wait(self, request_id: int, timeout_s: float) -> list[Episode]:
        deadline = time.monotonic() + timeout_s
        while request_id not in self._arrived:
            if not self._conn.poll(min(1.0, max(0.0, deadline - time.monotonic()))):
                if not self._process.is_alive():
                    raise CollectorError(
                        f"collector process exited with code {self._process.exitcode}"
                    )
                if time.monotonic() >= deadline:
                    raise CollectorError(f"collector gave no answer within {timeout_s:.0f} s")
                continue
            try:
                got_id, episodes, error = self._conn.recv()
            except (EOFError, OSError):
                self._process.join(timeout=5)
                raise CollectorError(
                    f"collector process exited with code {self._process.exitcode}"
                ) from None
            if error is not None:
                raise CollectorError(f"collector failed: {error}")
            self._arrived[got_id] = episodes
        return self._arrived.pop(request_id)

    def submit(self, policy: PolicySnapshot, first_episode_id: int, min_steps: int) -> Pending:
        request_id = self._send("collect", policy, first_episode_id, min_steps)
        return Pending(self, request_id, self.timeout_s)

    def collect(
        self, policy: PolicySnapshot, first_episode_id: int, min_steps: int
    ) -> list[Episode]:
        return self.submit(policy, first_episode_id, min_steps).result()

    def evaluate(self, policy: PolicySnapshot, unsupervised: bool = False) -> list[Episode]:
        return self.wait(self._send("evaluate", policy, unsupervised), self.timeout_s)

    def close(self) -> None:
        if self._process.is_alive():
            with contextlib.suppress(OSError):
                self._conn.send(None)
            self._process.join(timeout=5)
            if self._process.is_alive():
                self._process.kill()
        self._conn.close()
