"""``shepherd train``: a new or resumed run, in this process or on simulator workers.

A run that ends with an error says why in ``RUN_DIR/failure.json`` (``RunFailure``) once
it has started there; a launcher (the service) that passes ``--failure-file`` gets the
record there whatever the stage, a request refused before the run started included.

The long steps before training (Q^G's rollouts, fit and measurement; the supervisor's
RoA calibration) each show a bar as training does (``PhaseBars``); a launcher that
passes ``--progress-file`` gets the phase there too (``service.progress.PhaseFile``).
"""

from __future__ import annotations

import argparse
import contextlib
import json
import signal
import threading
from datetime import datetime
from pathlib import Path
from typing import Any

from agent.config import ConfigError, TrainConfig
from agent.progress import TRAINING, UNITS, ProgressFn, tee, throttled
from agent.run_dir import RunFailure
from agent.training import Progress, Trainer
from clients.cli.errors import failure_of
from clients.cli.spec import add_spec_flags, read_config, train_overrides


class _FailureReport:
    """Where this command writes its ``RunFailure`` if it ends with an error: the
    launcher's ``--failure-file`` at any stage, else the run directory once the run has
    started there (a refused request touches nothing stored)."""

    def __init__(self, path: Path | None) -> None:
        self.path = path

    def run_started(self, run_failure_path: Path) -> None:
        if self.path is None:
            self.path = run_failure_path
        RunFailure.clear(self.path)  # an earlier ending of this run no longer holds

    def write(self, failure: RunFailure) -> None:
        if self.path is not None:
            with contextlib.suppress(OSError):  # the error itself still ends the command
                failure.write(self.path)


class PhaseBars:
    """A ``ProgressFn`` that shows each phase before training as a tqdm bar (count, rate,
    ETA), closing it when the next begins. Training has its own bar, with its metrics."""

    def __init__(self, disable: bool) -> None:
        self.disable = disable
        self._phase: str | None = None
        self._bar: Any = None

    def __call__(self, phase: str, done: int, total: int | None) -> None:
        if phase == TRAINING:
            return
        if phase != self._phase:
            from tqdm import tqdm

            self.close()
            self._phase = phase
            unit = UNITS.get(phase, "it")
            self._bar = tqdm(
                total=total, desc=phase, unit=unit, dynamic_ncols=True, disable=self.disable
            )
        if done != self._bar.n:
            self._bar.update(done - self._bar.n)
        if total is not None and done >= total:
            # Closed now, so that its time is its own and not that of the step after it.
            self.close()

    def close(self) -> None:
        if self._bar is not None:
            self._bar.close()
        self._phase, self._bar = None, None


def _phase_sink(args: argparse.Namespace, bars: PhaseBars) -> ProgressFn:
    """Where the command reports its phases: its bars, and the launcher's file."""
    if not args.progress_file:
        return bars
    from service.progress import PhaseFile

    return tee(bars, throttled(PhaseFile(Path(args.progress_file))))


def cmd_train(args: argparse.Namespace) -> int:
    if threading.current_thread() is threading.main_thread():
        # SIGINT is how the service and `shepherd experiment` stop a run, the checkpoint
        # kept. A process started in the background of a non-interactive shell inherits
        # SIGINT ignored, and Python then raises no KeyboardInterrupt: take it back.
        signal.signal(signal.SIGINT, signal.default_int_handler)
    report = _FailureReport(Path(args.failure_file) if args.failure_file else None)
    try:
        return _train(args, report)
    except (Exception, KeyboardInterrupt) as exc:
        report.write(failure_of(exc))
        raise


def _train(args: argparse.Namespace, failure: _FailureReport) -> int:
    from service.runs.compose import DEFAULT_JOB, start_run

    overrides = train_overrides(args)
    if args.resume is not None:
        if args.run_dir is not None:
            raise ConfigError("give either --run-dir (new run) or --resume RUN_DIR, not both")
        if args.config is not None:
            raise ConfigError("--config starts a new run; a resumed run keeps its stored config")
        run_dir = Path(args.resume)
        cfg = None
    else:
        if args.config is not None:
            base = TrainConfig.build(read_config(args.config))
        else:
            base = TrainConfig.build(DEFAULT_JOB if args.task is None else {})
        cfg = base.with_overrides(overrides)
        stamp = datetime.now().strftime("%Y%m%d-%H%M%S")
        run_dir = Path(args.run_dir or f"runs/{cfg.task}-{cfg.method}-s{cfg.seed}-{stamp}")

    workers = _worker_options(args)
    bars = PhaseBars(disable=args.no_progress)
    on_phase = _phase_sink(args, bars)
    try:
        trainer, resumed = start_run(
            run_dir,
            cfg,
            resume=args.resume is not None,
            overrides=overrides,
            workers=workers,
            on_phase=on_phase,
        )
    finally:
        bars.close()
    failure.run_started(trainer.run.failure_path)
    publisher = None
    try:
        from service.transport.collector import ZenohCollector

        if isinstance(trainer.collector, ZenohCollector):
            from service.transport.worker_status import StatusPublisher, status_path

            # For the service, which shows a job's workers without joining its Zenoh session.
            publisher = StatusPublisher(trainer.collector, status_path(run_dir)).start()
        return _train_with_progress(trainer, resumed, run_dir, args.no_progress, on_phase)
    finally:
        report = getattr(trainer.collector, "report", None)
        trainer.close()
        if publisher is not None:
            publisher.close()
        if report is not None:
            print(report().describe())


def _worker_options(args: argparse.Namespace) -> Any:
    """``WorkerOptions`` when the command line asks for simulator workers, else None."""
    if not (args.workers or args.listen or args.connect):
        return None
    from service.transport.collector import WorkerOptions
    from service.transport.keys import check_endpoint

    if args.workers < 0:
        raise ConfigError("--workers must be 0 or more")
    if args.worker_lease <= 0:
        raise ConfigError("--worker-lease must be positive")
    try:
        listen = tuple(check_endpoint(e) for e in args.listen)
        connect = tuple(check_endpoint(e) for e in args.connect)
    except ValueError as exc:
        raise ConfigError(str(exc)) from None
    return WorkerOptions(
        local=args.workers,
        listen=listen,
        connect=connect,
        token_file=Path(args.token_file) if args.token_file else None,
        lease_s=args.worker_lease,
    )


def _print_fit_reports(cfg: TrainConfig, run_dir: Path) -> None:
    """What the run's Q^G and its supervisor's estimate cost and how good they are."""
    from service.runs.guide_q_store import GuideQReport

    report_path = run_dir / "guide_q.json"
    if report_path.exists():
        print(GuideQReport.read(report_path).describe())
    roa_path = run_dir / "roa.json"
    if cfg.supervisor.enabled and roa_path.exists():
        from supervisor.estimators import roa_report

        print(roa_report(json.loads(roa_path.read_text())).describe())


def _train_with_progress(
    trainer: Trainer, resumed: bool, run_dir: Path, quiet: bool, on_phase: ProgressFn
) -> int:
    from tqdm import tqdm

    from clients.plotting import load_eval_curves, plot_safety, plot_success

    cfg = trainer.cfg
    _print_fit_reports(cfg, run_dir)
    if resumed:
        print(f"resuming {run_dir} at {trainer.counters.env_steps} env steps of {cfg.steps}")
    if trainer.counters.env_steps >= cfg.steps:
        print(
            f"{run_dir} is already complete ({cfg.steps} env steps); raise --steps to train further"
        )
        return 0
    print(
        f"training {cfg.task} with method '{cfg.method}', seed {cfg.seed}, "
        f"{cfg.steps} env steps -> {run_dir}"
    )
    with tqdm(
        total=cfg.steps,
        initial=trainer.counters.env_steps,
        unit="step",
        dynamic_ncols=True,
        disable=quiet,
        desc="env steps",
    ) as bar:
        report = getattr(trainer.collector, "report", None)

        def show(p: Progress) -> None:
            on_phase(TRAINING, p.env_steps, p.total_steps)
            bar.update(p.env_steps - bar.n)
            success = "-" if p.last_success_rate is None else f"{p.last_success_rate:.2f}"
            workers = "" if report is None else f", {len(report().live_workers)} workers"
            bar.set_postfix_str(
                f"eval success {success}, takeover {p.takeover_fraction:.2f}, "
                f"violations {p.safety_violations}{workers}"
            )

        trainer.on_progress = show
        on_phase(TRAINING, trainer.counters.env_steps, cfg.steps)
        last = trainer.train()
    plot = plot_success(load_eval_curves([run_dir]), run_dir / "success.png")
    safety = plot_safety([run_dir], run_dir / "safety.png")
    if last is not None and last["success_rate"] is not None:
        print(f"test success rate at {last['env_steps']} env steps: {last['success_rate']:.2f}")
    if last is not None:
        print(
            f"safety: {trainer.counters.safety_violations} unsafe training episodes, "
            f"{last['safety_violations']} unsafe test episodes, takeover fraction "
            f"{last['takeover_fraction']:.2f} in the last evaluation"
        )
    if last is not None and last.get("success_rate_unsupervised") is not None:
        print(
            f"policy alone: success {last['success_rate_unsupervised']:.2f}, "
            f"{last['safety_violations_unsupervised']} unsafe test episodes"
        )
    print(f"metrics: {run_dir / 'metrics.jsonl'}\nplot: {plot}, {safety}")
    return 0


def add_commands(sub: Any) -> None:
    train = sub.add_parser(
        "train", help="train TD3 + HER on a task (default: a short FetchReach run)"
    )
    add_spec_flags(train)
    train.add_argument("--run-dir", help="where the new run is written (default: runs/...)")
    train.add_argument("--resume", metavar="RUN_DIR", help="continue a stopped or killed run")
    train.add_argument("--no-progress", action="store_true", help="no progress bar")
    train.add_argument(
        "--workers",
        type=int,
        default=0,
        help="collect on N simulator worker processes over Zenoh on loopback (default 0: "
        "in this process); the episodes are the same",
    )
    train.add_argument(
        "--listen",
        action="append",
        default=[],
        metavar="ENDPOINT",
        help="accept workers on this Zenoh endpoint, e.g. tcp/0.0.0.0:7447 (repeatable)",
    )
    train.add_argument(
        "--connect",
        action="append",
        default=[],
        metavar="ENDPOINT",
        help="reach workers through this Zenoh router, e.g. tcp/ROUTER:7447 (repeatable)",
    )
    train.add_argument(
        "--token-file",
        help="the job token for workers: read if it exists, else written there "
        "(default: RUN_DIR/workers/job.token)",
    )
    train.add_argument(
        "--worker-lease",
        type=float,
        default=5.0,
        help="seconds after which a silent worker is lost and its episodes reassigned",
    )
    # For a launcher (the service's job runner), not for people: where the failure
    # record goes, a request refused before the run started included.
    train.add_argument("--failure-file", help=argparse.SUPPRESS)
    # Likewise: where the phase of the run is kept while it runs (service.progress.PhaseFile).
    train.add_argument("--progress-file", help=argparse.SUPPRESS)
    train.set_defaults(func=cmd_train)
