"""The training loop: collect whole episodes, store them, train, evaluate, checkpoint.

The loop owns no environment: a ``Collector`` runs the episode loop, in this process
or on simulator workers, and hands back whole episodes. The schedule is the paper's
synchronous one: a round collects ``train_every`` env steps with the current actor,
then runs ``gradient_steps`` updates.
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any, Protocol, runtime_checkable

import numpy as np
import torch

from agent.config import TrainConfig
from agent.episode import Episode
from agent.guide_q import GuideQ
from agent.learner import Learner
from agent.policy import PolicySnapshot
from agent.run_dir import RunDirectory, RunDirError
from controllers.protocols import Actor, TaskShape


class TrainingDiverged(ValueError):
    """A loss or an observation is NaN or infinite. Raised before the round is logged or
    checkpointed, so the run directory keeps its last finite checkpoint."""


def non_finite_episode(episodes: list[Episode]) -> str | None:
    """What is not finite in these episodes (None if all is)."""
    for e in episodes:
        for name in ("obs", "achieved_goal", "desired_goal", "rewards"):
            if not np.all(np.isfinite(getattr(e, name))):
                return f"{name} of episode {e.episode_id}"
    return None


class CollectorError(RuntimeError):
    """A collector could not deliver: its process or its workers died, or a wait ran out."""


class PendingEpisodes(Protocol):
    def result(self) -> list[Episode]:
        """Block until the episodes are here (collectors bound every wait)."""
        ...


@runtime_checkable
class LearnsOnline(Protocol):
    """A supervisor's estimate that learns from the run's own episodes (the risk critic):
    called after each round's updates, checkpointed with the run."""

    def update_online(self, episodes: list[Episode], env_steps: int) -> dict[str, float]:
        """Learn from the round's training episodes; metrics for the round's row."""
        ...

    def online_state(self) -> dict[str, Any]: ...

    def load_online_state(self, state: dict[str, Any]) -> None: ...


class Collector(Protocol):
    """Runs episodes of the episode loop and returns them whole."""

    def submit(
        self, policy: PolicySnapshot, first_episode_id: int, min_steps: int
    ) -> PendingEpisodes:
        """Explore with ``policy`` until at least ``min_steps`` env steps are gathered;
        episode ids count up from ``first_episode_id``. May return before they are."""
        ...

    def evaluate(self, policy: PolicySnapshot, unsupervised: bool = False) -> list[Episode]:
        """Run the task's fixed test set with the noiseless policy: under the run's
        supervisor where the collector supervises evaluations, or, ``unsupervised``, without it
        (the policy alone)."""
        ...

    def close(self) -> None: ...


@dataclass
class Progress:
    """What a progress display needs after each round."""

    env_steps: int
    total_steps: int
    steps_per_second: float
    last_success_rate: float | None
    takeover_fraction: float = 0.0
    """The last round's share of steps where the supervisor gave control to the guide."""
    safety_violations: int = 0
    """Training episodes so far that entered the task's unsafe set."""


@dataclass
class Counters:
    env_steps: int = 0
    episodes: int = 0
    rounds: int = 0
    next_eval: int = 0
    next_checkpoint: int = 0
    wall_time: float = 0.0
    safety_violations: int = 0
    """Training episodes so far that entered the unsafe set (older checkpoints: from 0)."""


def supervision_stats(episodes: list[Episode]) -> dict[str, Any]:
    """What the supervisor did and how safe the episodes were; recorded with the
    supervisor off too (takeovers are then 0), so runs can be compared."""
    steps = sum(len(e) for e in episodes)
    return {
        "takeover_fraction": float(sum(e.guide_acted.sum() for e in episodes) / max(1, steps)),
        "takeovers_per_episode": float(
            sum(e.takeover.sum() for e in episodes) / max(1, len(episodes))
        ),
        "safety_violations": int(sum(e.violated for e in episodes)),
        **violations_by_predicate(episodes),
    }


def violation_key(name: str) -> str:
    """The metrics key of one predicate's count: ``safety_violations/<name>``, spaces as
    underscores (``safety_violations/object_off_the_table``)."""
    return "safety_violations/" + name.replace(" ", "_")


def violations_by_predicate(episodes: list[Episode]) -> dict[str, int]:
    """Per named predicate, the episodes in which it fired; an episode where several
    fired counts once in ``safety_violations`` and once under each of them."""
    counts: dict[str, int] = {}
    for e in episodes:
        for name, fired in e.violated_by().items():
            key = violation_key(name)
            counts[key] = counts.get(key, 0) + int(fired)
    return counts


def evaluation_row(episodes: list[Episode], env_steps: int, wall_time: float) -> dict[str, Any]:
    success = [e.success for e in episodes]
    return {
        "kind": "eval",
        "env_steps": env_steps,
        "wall_time": round(wall_time, 3),
        "success_rate": float(np.mean(success)) if not np.all(np.isnan(success)) else None,
        "mean_return": float(np.mean([e.total_reward for e in episodes])),
        "episodes": len(episodes),
        **supervision_stats(episodes),
    }


UNSUPERVISED_VIOLATIONS = "safety_violations_unsupervised/"
"""The prefix of one predicate's count in the unsupervised evaluation."""


def unsupervised_evaluation_fields(episodes: list[Episode]) -> dict[str, Any]:
    """The policy alone on the test set, beside a supervised evaluation: its success,
    return and unsafe episodes (in total and per predicate), under ``_unsupervised`` keys
    (``safety_violations_unsupervised/<name>`` per predicate)."""
    row = evaluation_row(episodes, 0, 0.0)
    fields = {
        "success_rate_unsupervised": row["success_rate"],
        "mean_return_unsupervised": row["mean_return"],
        "safety_violations_unsupervised": row["safety_violations"],
    }
    prefix = violation_key("")
    for key, count in row.items():
        if key.startswith(prefix):
            fields[UNSUPERVISED_VIOLATIONS + key[len(prefix) :]] = count
    return fields


def takeover_states(episodes: list[Episode]) -> list[list[float]]:
    """``[*obs, *goal]`` of every step where the guide took over, for plotting where
    the learner was stopped (a handful per episode, so they fit in a metrics row)."""
    return [
        [round(float(v), 5) for v in (*e.obs[t], *e.desired_goal[t])]
        for e in episodes
        for t in np.flatnonzero(e.takeover)
    ]


def evaluates_unsupervised(cfg: TrainConfig) -> bool:
    """Whether each evaluation runs the policy alone too: the supervisor is on and judges
    the evaluations (else they already are the policy alone), and the setting asks for it."""
    sc = cfg.supervisor
    return sc.enabled and sc.in_evaluation and cfg.schedule.eval_unsupervised


def use_threads(torch_threads: int) -> None:
    """Set torch's thread count for this process (0: leave torch's own choice). Called
    before the fits that precede training as well (Q^G, the supervisor's estimate): with
    two threads on a loaded two-core machine, OpenMP's waiting made a fit many times
    slower than with one."""
    if torch_threads:
        torch.set_num_threads(torch_threads)


class Trainer:
    """One run, from a fresh run directory or resumed from its checkpoint."""

    def __init__(
        self,
        cfg: TrainConfig,
        task: TaskShape,
        collector: Collector,
        run: RunDirectory,
        on_progress: Callable[[Progress], None] | None = None,
        guide: Actor | None = None,
        guide_q: GuideQ | None = None,
        online: LearnsOnline | None = None,
    ) -> None:
        self.cfg = cfg
        self.online = online
        """The supervisor's estimate, where it learns from the run's episodes."""
        self.collector = collector
        self.run = run
        self.on_progress = on_progress
        use_threads(cfg.torch_threads)
        self.learner = Learner(cfg, task, guide, guide_q)
        sched = cfg.schedule
        self.counters = Counters(next_eval=sched.eval_every, next_checkpoint=sched.checkpoint_every)
        self.last_success: float | None = None
        self.in_flight: PolicySnapshot | None = None
        """With overlap: the actor that the round being collected uses."""

    def resume(self) -> bool:
        """Load the run's checkpoint, if any, and drop metrics written after it."""
        state = self.run.load_checkpoint()
        if state is None:
            self.run.truncate_metrics(0)
            return False
        try:
            self.learner.load_state_dict(state["learner"])
        except (KeyError, ValueError, RuntimeError) as exc:
            raise RunDirError(
                f"checkpoint in '{self.run.path}' does not fit this run: {exc}"
            ) from None
        if self.online is not None and "online" in state:
            self.online.load_online_state(state["online"])
        self.counters = Counters(**state["counters"])
        self.last_success = state.get("last_success")
        in_flight = state.get("in_flight")
        self.in_flight = (
            None
            if in_flight is None
            else PolicySnapshot.from_arrays({k: v.numpy() for k, v in in_flight.items()})
        )
        self.run.truncate_metrics(self.counters.env_steps)
        return True

    def checkpoint(self) -> None:
        started = time.perf_counter()
        state = {
            "learner": self.learner.state_dict(),
            "counters": vars(self.counters).copy(),
            "last_success": self.last_success,
            "in_flight": None if self.in_flight is None else self.in_flight.to_arrays(),
        }
        if self.online is not None:
            state["online"] = self.online.online_state()
        self.run.save_checkpoint(state)
        self.counters.wall_time += time.perf_counter() - started

    def train(self) -> dict[str, Any] | None:
        """Run until ``cfg.steps`` env steps; return the last evaluation row."""
        cfg, c = self.cfg, self.counters
        sched = cfg.schedule
        last_eval: dict[str, Any] | None = None
        if c.env_steps >= cfg.steps:
            return None
        self._mirror_to_tensorboard()
        # A round's time runs from the moment its collection is asked for to the end of its
        # updates: collection and training, not evaluation or checkpointing.
        started = time.perf_counter()
        pending = self.collector.submit(
            self.in_flight or self.learner.snapshot(),
            c.episodes,
            min(sched.train_every, cfg.steps - c.env_steps),
        )
        while True:
            episodes = pending.result()
            self._check_finite(episodes, None)
            self.learner.add_episodes(episodes)
            steps = sum(len(e) for e in episodes)
            c.env_steps += steps
            c.episodes += len(episodes)
            c.rounds += 1
            remaining = cfg.steps - c.env_steps
            self.in_flight = None
            if sched.overlap and remaining > 0:
                # Collect the next round now, with the actor as it is before this round's
                # updates, while this process trains.
                self.in_flight = self.learner.snapshot()
                pending = self.collector.submit(
                    self.in_flight, c.episodes, min(sched.train_every, remaining)
                )
            row = self._train_round(steps, episodes)
            self._check_finite(None, row)
            c.safety_violations += row["safety_violations"]
            row["safety_violations_total"] = c.safety_violations
            if cfg.supervisor.enabled:
                row["takeover_states"] = takeover_states(episodes)
            elapsed = time.perf_counter() - started
            c.wall_time += elapsed
            row.update(wall_time=round(c.wall_time, 3), steps_per_second=round(steps / elapsed, 2))
            self.run.append_metrics(row)
            if c.env_steps >= c.next_eval or remaining <= 0:
                last_eval = self.evaluate()
                while c.next_eval <= c.env_steps:
                    c.next_eval += sched.eval_every
            if c.env_steps >= c.next_checkpoint or remaining <= 0:
                while c.next_checkpoint <= c.env_steps:
                    c.next_checkpoint += sched.checkpoint_every
                self.checkpoint()
            if self.on_progress is not None:
                self.on_progress(
                    Progress(
                        c.env_steps,
                        cfg.steps,
                        steps / elapsed,
                        self.last_success,
                        row["takeover_fraction"],
                        c.safety_violations,
                    )
                )
            if remaining <= 0:
                return last_eval
            started = time.perf_counter()
            if not sched.overlap:
                pending = self.collector.submit(
                    self.learner.snapshot(), c.episodes, min(sched.train_every, remaining)
                )

    def _mirror_to_tensorboard(self) -> None:
        """Every metrics row from here on goes to TensorBoard too (the ``tensorboard``
        setting). Started here, after a resume has truncated metrics.jsonl, since the event
        file is rebuilt from the rows it keeps."""
        if self.cfg.tensorboard:
            self.run.start_scalar_log()

    def _check_finite(self, episodes: list[Episode] | None, row: dict[str, Any] | None) -> None:
        """Stop on a NaN or infinity before it is stored (it would poison the buffer and
        normalisers for good) or checkpointed (the last checkpoint stays a finite one)."""
        what = None if episodes is None else non_finite_episode(episodes)
        if row is not None:
            bad = [k for k, v in row.items() if isinstance(v, float) and not math.isfinite(v)]
            what = ", ".join(bad) if bad else None
        if what is not None:
            raise TrainingDiverged(
                f"{what} not finite (NaN or infinity) at {self.counters.env_steps} env steps; "
                f"the last checkpoint is kept"
            )

    def _train_round(self, steps: int, episodes: list[Episode]) -> dict[str, Any]:
        """The round's gradient steps; returns its metrics row (timing added by the caller)."""
        c, sched = self.counters, self.cfg.schedule
        gradient_steps = 0
        if c.env_steps >= sched.learning_starts:
            gradient_steps = math.ceil(steps * sched.gradient_steps / sched.train_every)
        started = time.perf_counter()
        losses = self.learner.train(gradient_steps, c.env_steps)
        train_seconds = time.perf_counter() - started
        # After the learner's updates: the estimate judges the next round with what it
        # learnt from this one.
        online = {} if self.online is None else self.online.update_online(episodes, c.env_steps)
        successes = [e.success for e in episodes if not math.isnan(e.success)]
        return {
            "kind": "train",
            "round": c.rounds,
            "env_steps": c.env_steps,
            "episodes": c.episodes,
            "wall_time": 0.0,
            "steps_per_second": 0.0,
            "gradient_steps": gradient_steps,
            "train_seconds": round(train_seconds, 4),
            "train_success_rate": float(np.mean(successes)) if successes else None,
            "buffer_size": self.learner.buffer.size,
            **supervision_stats(episodes),
            **losses,
            **online,
        }

    def close(self) -> None:
        """Release the collector (a child process, for example), then the run. The run is
        released even when the collector's close raises: a run left held refuses every
        later trainer of it, a resume included, for as long as this process lives."""
        try:
            self.collector.close()
        finally:
            self.run.release()

    def evaluate(self) -> dict[str, Any]:
        """The test set as the run's evaluations have it (supervised where the supervisor
        judges them), and with the supervisor on also the policy alone, in one row."""
        started = time.perf_counter()
        policy = self.learner.snapshot()
        episodes = self.collector.evaluate(policy)
        self.counters.wall_time += time.perf_counter() - started
        row = evaluation_row(episodes, self.counters.env_steps, self.counters.wall_time)
        if evaluates_unsupervised(self.cfg):
            # After the supervised pass, which it cannot change: every test episode starts
            # from its own reset seed and draws no noise, and the supervisor is not run.
            started = time.perf_counter()
            alone = self.collector.evaluate(policy, unsupervised=True)
            self.counters.wall_time += time.perf_counter() - started
            row.update(unsupervised_evaluation_fields(alone))
        self.last_success = row["success_rate"]
        self.run.append_metrics(row)
        return row
