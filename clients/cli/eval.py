"""``shepherd eval`` and ``shepherd render``: a trained policy (a run directory or a policy
file) on its task's fixed test set, with or without the run's supervisor, and one test
episode filmed offscreen as an animated GIF.

The test episodes are those of training's own evaluation: the same collector
(``LocalCollector.evaluate``) on the same pairs, summed up by the same
``evaluation_row``.
"""

from __future__ import annotations

import argparse
import json
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any

from agent.config import ConfigError
from clients.cli.export import LoadedPolicy, actor_of, load_source

if TYPE_CHECKING:
    from agent.episode import Episode
    from controllers.protocols import Supervisor
    from controllers.tasks import GymTask


@dataclass(frozen=True)
class PolicyEvaluation:
    """A policy's score on the test set: success and the unsafe episodes per predicate."""

    task: str
    source: str
    supervisor: bool
    episodes: int
    success_rate: float | None
    mean_return: float
    unsafe_episodes: int
    takeover_fraction: float
    takeovers_per_episode: float
    unsafe_by: dict[str, int] = field(default_factory=dict)
    """Per unsafe predicate, by its name, the test episodes where it fired."""

    def describe(self) -> str:
        success = "-" if self.success_rate is None else f"{self.success_rate:.2f}"
        per = ", ".join(f"{name} {n}" for name, n in self.unsafe_by.items())
        supervised = (
            f"supervisor on: takeover fraction {self.takeover_fraction:.2f}, "
            f"{self.takeovers_per_episode:.2f} takeovers per episode"
            if self.supervisor
            else "supervisor off"
        )
        return (
            f"{self.task}, {self.source}; {supervised}\n"
            f"success rate {success} on {self.episodes} test pairs, mean return "
            f"{self.mean_return:.1f}; unsafe in {self.unsafe_episodes} of {self.episodes}"
            + (f" ({per})" if per else "")
        )


def _supervisor(loaded: LoadedPolicy, task: GymTask, wanted: bool | None) -> Supervisor | None:
    """The run's own supervisor (its settings, its fitted estimate) where asked for; by
    default as the run's evaluations had it."""
    cfg = loaded.config
    if wanted is None:
        wanted = cfg is not None and cfg.supervisor.enabled and cfg.supervisor.in_evaluation
    if not wanted:
        return None
    if cfg is None or loaded.run_dir is None:
        raise ConfigError(
            "--supervisor on: a policy file holds no supervisor; give the run directory"
        )
    if not cfg.supervisor.enabled:
        raise ConfigError(
            f"--supervisor on: '{loaded.run_dir}' was trained without the supervisor and "
            "holds no fitted estimate"
        )
    from agent.progress import no_progress
    from service.runs.compose import supervisor_for

    # The run's stored estimate is read back, so there is no fit to show progress of.
    return supervisor_for(loaded.run_dir, cfg, task, task.info().shape, no_progress).supervisor


def _episodes_wanted(loaded: LoadedPolicy, episodes: int | None) -> int:
    from controllers.tasks import TEST_SET_SIZE

    if episodes is not None and episodes < 1:
        raise ConfigError("--episodes must be at least 1")
    if episodes is not None:
        return episodes
    return TEST_SET_SIZE if loaded.config is None else loaded.config.schedule.test_set_size


def test_set_episodes(
    loaded: LoadedPolicy, task: GymTask, supervisor: Supervisor | None, count: int
) -> list[Episode]:
    """The policy, without noise, on the first ``count`` test pairs: training's evaluation."""
    from agent.config import ExplorationConfig
    from service.runs.collection import LocalCollector

    # The run seed and exploration only shape training episodes, never the test pairs.
    collector = LocalCollector(task, 0, ExplorationConfig(), count, supervisor, True)
    return collector.evaluate(actor_of(loaded))


def evaluate(
    loaded: LoadedPolicy, supervisor: bool | None, episodes: int | None
) -> PolicyEvaluation:
    """``PolicyEvaluation`` of the policy on its task's test set."""
    from agent.training import evaluation_row
    from controllers.tasks import GymTask

    task = GymTask(loaded.policy.task)
    guard = _supervisor(loaded, task, supervisor)
    runs = test_set_episodes(loaded, task, guard, _episodes_wanted(loaded, episodes))
    row = evaluation_row(runs, int(loaded.policy.trained.get("env_steps", 0)), 0.0)
    unsafe_by: dict[str, int] = {}
    for e in runs:
        for name, fired in e.violated_by().items():
            unsafe_by[name] = unsafe_by.get(name, 0) + int(fired)
    return PolicyEvaluation(
        task=loaded.policy.task,
        source=loaded.describe(),
        supervisor=guard is not None,
        episodes=len(runs),
        success_rate=row["success_rate"],
        mean_return=row["mean_return"],
        unsafe_episodes=row["safety_violations"],
        takeover_fraction=row["takeover_fraction"],
        takeovers_per_episode=row["takeovers_per_episode"],
        unsafe_by=unsafe_by,
    )


def render(loaded: LoadedPolicy, out: Path, pair: int, supervisor: bool | None, size: int) -> str:
    """Film test pair ``pair`` as an animated GIF at ``out``; returns what was written."""
    from agent.rollout import run_episode
    from controllers.offscreen import FilmedTask, RenderUnavailable, write_gif
    from controllers.tasks import GymTask, fixed_test_seeds

    if pair < 0:
        raise ConfigError("--pair must be 0 or more")
    if not 16 <= size <= 1024:
        raise ConfigError("--size must be between 16 and 1024 pixels")
    task = GymTask(loaded.policy.task)
    guard = _supervisor(loaded, task, supervisor)
    try:
        filmed = FilmedTask(task, size, size)
    except RenderUnavailable as exc:
        raise ConfigError(str(exc)) from None
    try:
        seed = fixed_test_seeds(pair + 1)[pair]
        e = run_episode(
            filmed,
            actor_of(loaded),
            episode_id=-1 - pair,
            reset_seed=seed,
            supervisor=guard,
        )
        out.parent.mkdir(parents=True, exist_ok=True)
        write_gif(filmed.frames, out, filmed.seconds_per_step, e.guide_acted.tolist())
    finally:
        filmed.close()
    outcome = "success" if e.success == 1.0 else "no success"
    unsafe = ", unsafe" if e.violated else ""
    return f"wrote {out}: test pair {pair}, {len(filmed.frames)} frames ({outcome}{unsafe})"


def _supervisor_flag(args: argparse.Namespace) -> bool | None:
    return None if args.supervisor is None else args.supervisor == "on"


def _start_rendering() -> None:
    """Find the GL backend first: a missing one is refused before anything is evaluated."""
    from controllers.offscreen import RenderUnavailable, offscreen_backend

    try:
        offscreen_backend()
    except RenderUnavailable as exc:
        raise ConfigError(str(exc)) from None


def cmd_eval(args: argparse.Namespace) -> int:
    if args.video is not None:
        _start_rendering()
    loaded = load_source(args.source, args.task)
    report = evaluate(loaded, _supervisor_flag(args), args.episodes)
    print(json.dumps(asdict(report)) if args.json else report.describe())
    if args.video is not None:
        print(render(loaded, Path(args.video), 0, _supervisor_flag(args), args.size))
    return 0


def cmd_render(args: argparse.Namespace) -> int:
    from agent.run_dir import RunFailure
    from clients.cli.errors import failure_of

    try:
        _start_rendering()
        loaded = load_source(args.source, args.task)
        print(render(loaded, Path(args.output), args.pair, _supervisor_flag(args), args.size))
    except Exception as exc:
        if args.failure_file:  # for the service, which reports the reason to its client
            failure_of(exc).write(Path(args.failure_file))
        raise
    if args.failure_file:
        RunFailure.clear(Path(args.failure_file))
    return 0


def _source_flags(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("source", metavar="RUN_DIR|POLICY", help="a run directory or policy file")
    parser.add_argument("--task", help="the task (checked against the policy's own)")
    parser.add_argument(
        "--supervisor",
        choices=("on", "off"),
        help="the run's supervisor (its settings and fitted estimate) on or off "
        "(default: as the run's evaluations had it; off for a policy file)",
    )
    parser.add_argument("--size", type=int, default=256, help="video frame size in pixels")


def add_commands(sub: Any) -> None:
    ev = sub.add_parser("eval", help="a trained policy on its task's test set")
    _source_flags(ev)
    ev.add_argument(
        "--episodes", type=int, help="test pairs (default: the run's test set, else 100)"
    )
    ev.add_argument("--json", action="store_true", help="print the report as JSON")
    ev.add_argument("--video", metavar="GIF", help="also film test pair 0 as an animated GIF")
    ev.set_defaults(func=cmd_eval)
    rd = sub.add_parser("render", help="film one test episode of a trained policy (GIF)")
    _source_flags(rd)
    rd.add_argument("-o", "--output", default="episode.gif", help="GIF file to write")
    rd.add_argument("--pair", type=int, default=0, help="which test pair (default 0)")
    # For the service: where the reason goes if it fails.
    rd.add_argument("--failure-file", help=argparse.SUPPRESS)
    rd.set_defaults(func=cmd_render)
