"""``shepherd``: train, resume and plot from the command line, and serve and use the service.

User mistakes (an unknown task, a bad setting, a foreign run directory) end with one
line naming the problem and exit status 2; nothing stored is touched.
"""

from __future__ import annotations

import argparse
import json
import os
import re
import signal
import sys
import threading
from datetime import datetime
from pathlib import Path
from typing import Any

from agent.config import ConfigError, TrainConfig
from agent.run_dir import RunDirError
from agent.training import Progress, Trainer, TrainingDiverged
from clients.client import ServiceError
from controllers.guides import GuideError
from controllers.tasks import UnknownTaskError
from service.store import DataDirBusy
from supervisor.lyapunov import EstimateError, NoModelError

USER_ERRORS = (
    ConfigError,
    RunDirError,
    UnknownTaskError,
    GuideError,
    DataDirBusy,
    NoModelError,
    EstimateError,
)


def _parse_value(text: str) -> Any:
    try:
        return json.loads(text)
    except json.JSONDecodeError:
        return text


def _parse_sets(pairs: list[str]) -> dict[str, Any]:
    out: dict[str, Any] = {}
    for pair in pairs:
        key, sep, value = pair.partition("=")
        if not sep or not key:
            raise ConfigError(f"--set expects KEY=VALUE, got '{pair}'")
        out[key.strip()] = _parse_value(value)
    return out


def _train_overrides(args: argparse.Namespace) -> dict[str, Any]:
    """The settings this command line asks for, as dotted keys."""
    flags = {
        "task": args.task,
        "method": args.method,
        "steps": args.steps,
        "seed": args.seed,
        "schedule.eval_every": args.eval_every,
        "torch_threads": args.threads,
        "schedule.overlap": True if args.overlap else None,
        "guidance.guide": args.guide,
        "supervisor.enabled": None if args.supervisor is None else args.supervisor == "on",
    }
    overrides = {k: v for k, v in flags.items() if v is not None}
    overrides.update(_parse_sets(args.set))
    return overrides


def _read_config(source: str) -> dict[str, Any]:
    """A job spec as JSON, from a file or from stdin ('-')."""
    try:
        text = sys.stdin.read() if source == "-" else Path(source).read_text()
    except OSError as exc:
        raise ConfigError(f"cannot read --config '{source}': {exc.strerror}") from None
    try:
        data = json.loads(text)
    except json.JSONDecodeError as exc:
        raise ConfigError(f"--config '{source}' is not valid JSON: {exc}") from None
    if not isinstance(data, dict):
        raise ConfigError(f"--config '{source}' must hold a JSON object of settings")
    return data


def cmd_train(args: argparse.Namespace) -> int:
    from service.jobs import DEFAULT_JOB, start_run

    if threading.current_thread() is threading.main_thread():
        # SIGINT is how the service and `shepherd experiment` stop a run, the checkpoint
        # kept. A process started in the background of a non-interactive shell inherits
        # SIGINT ignored, and Python then raises no KeyboardInterrupt: take it back.
        signal.signal(signal.SIGINT, signal.default_int_handler)
    overrides = _train_overrides(args)
    if args.resume is not None:
        if args.run_dir is not None:
            raise ConfigError("give either --run-dir (new run) or --resume RUN_DIR, not both")
        if args.config is not None:
            raise ConfigError("--config starts a new run; a resumed run keeps its stored config")
        run_dir = Path(args.resume)
        cfg = None
    else:
        if args.config is not None:
            base = TrainConfig.build(_read_config(args.config))
        else:
            base = TrainConfig.build(DEFAULT_JOB if args.task is None else {})
        cfg = base.with_overrides(overrides)
        stamp = datetime.now().strftime("%Y%m%d-%H%M%S")
        run_dir = Path(args.run_dir or f"runs/{cfg.task}-{cfg.method}-s{cfg.seed}-{stamp}")

    workers = _worker_options(args)
    trainer, resumed = start_run(
        run_dir, cfg, resume=args.resume is not None, overrides=overrides, workers=workers
    )
    publisher = None
    try:
        from service.zenoh_collection import ZenohCollector

        if isinstance(trainer.collector, ZenohCollector):
            from service.worker_status import StatusPublisher, status_path

            # For the service, which shows a job's workers without joining its Zenoh session.
            publisher = StatusPublisher(trainer.collector, status_path(run_dir)).start()
        return _train_with_progress(trainer, resumed, run_dir, quiet=args.no_progress)
    finally:
        report = getattr(trainer.collector, "report", None)
        trainer.close()
        if publisher is not None:
            publisher.close()
        if report is not None:
            print(_workers_line(report()))


def _worker_options(args: argparse.Namespace) -> Any:
    """``WorkerOptions`` when the command line asks for simulator workers, else None."""
    if not (args.workers or args.listen or args.connect):
        return None
    from service.protocol import check_endpoint
    from service.zenoh_collection import WorkerOptions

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


def _workers_line(report: dict[str, Any]) -> str:
    lost = "; ".join(f"{w} ({why})" for w, why in report["lost_workers"].items()) or "none"
    rejected = sum(report["rejected"].values())
    reasons = ", ".join(f"{k} {v}" for k, v in sorted(report["rejected"].items()))
    return (
        f"workers: episodes {report['episodes_by_worker'] or 'none'}; lost: {lost}; "
        f"rejected frames: {rejected}" + (f" ({reasons})" if reasons else "")
    )


def cmd_router(args: argparse.Namespace) -> int:
    from clients.router import main_from_args

    try:
        return main_from_args(args)
    except ValueError as exc:
        raise ConfigError(str(exc)) from None


def cmd_worker(args: argparse.Namespace) -> int:
    from clients.worker import main_from_args

    try:
        return main_from_args(args)
    except ValueError as exc:
        raise ConfigError(str(exc)) from None


def _train_with_progress(trainer: Trainer, resumed: bool, run_dir: Path, quiet: bool) -> int:
    from tqdm import tqdm

    from clients.plotting import load_eval_curves, plot_safety, plot_success

    cfg = trainer.cfg
    report_path = run_dir / "guide_q.json"
    if report_path.exists():
        r = json.loads(report_path.read_text())
        seconds = r["gather_seconds"] + r["fit_seconds"] + r.get("quality_seconds", 0.0)
        over = f" over {r['v0_horizon']} steps" if r.get("v0_horizon") else ""
        print(f"Q^G ({r['cache']}): fitted on {r['env_steps']} guide env steps in "
              f"{seconds:.0f} s (not counted in the run's env steps); V^G(s0) error "
              f"{r['v0_mean_error']:+.2f}, correlation {r['v0_correlation']:.2f} with the "
              f"guide's discounted returns{over}")  # fmt: skip
    roa_path = run_dir / "roa.json"
    if cfg.supervisor.enabled and roa_path.exists():
        from supervisor.kinds import roa_report

        print(roa_report(json.loads(roa_path.read_text())).describe())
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
            bar.update(p.env_steps - bar.n)
            success = "-" if p.last_success_rate is None else f"{p.last_success_rate:.2f}"
            workers = "" if report is None else f", {len(report()['live_workers'])} workers"
            bar.set_postfix_str(
                f"eval success {success}, takeover {p.takeover_fraction:.2f}, "
                f"violations {p.safety_violations}{workers}"
            )

        trainer.on_progress = show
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
    print(f"metrics: {run_dir / 'metrics.jsonl'}\nplot: {plot}, {safety}")
    return 0


def _takeover_errors(run_dir: Path, task: str, estimate: Any) -> Any:
    """The error states where the guide took over in a supervised run of ``task``."""
    import numpy as np

    from agent.run_dir import RunDirectory

    run = RunDirectory.open(run_dir)
    cfg = run.load_config()
    if cfg.task != task or not cfg.supervisor.enabled:
        raise ConfigError(f"--run '{run_dir}' is not a supervised run of {task}")
    states = [s for r in run.read_metrics() for s in r.get("takeover_states", [])]
    if not states:
        return np.zeros((0, len(estimate.p)))
    flat = np.asarray(states)
    n = len(estimate.p)
    return estimate.error(flat[:, :n], flat[:, n:])


def cmd_roa_estimate(args: argparse.Namespace) -> int:
    from agent.supervisor_config import ModelSupervisorConfig
    from clients.roa_plot import plot_roa_slice
    from service.roa_store import load_or_estimate, load_or_measure_predicted
    from supervisor.models import model_problem

    settings: dict[str, int] = {}
    for flag, value, fields in (
        ("--starts", args.starts, ("starts",)),
        ("--samples", args.samples, ("check_samples", "conservatism_samples")),
    ):
        if value is not None:
            if value < 1:
                raise ConfigError(f"{flag} must be at least 1")
            settings.update(dict.fromkeys(fields, value))
    if args.lookahead is not None and args.lookahead < 0:
        raise ConfigError("--lookahead must be 0 or more")
    cfg = ModelSupervisorConfig.model_validate(
        settings if args.lookahead is None else {**settings, "lookahead": args.lookahead}
    )
    problem = model_problem(args.task)
    print(f"estimating the region of attraction of the built-in guide on {args.task} ...")
    estimate, report = load_or_estimate(args.task, cfg)
    print(report.describe())
    predicted, lookahead = None, None
    if cfg.lookahead > 0:
        predicted, lookahead = load_or_measure_predicted(args.task, cfg, estimate)
        print(lookahead.describe())
    takeovers = None
    if args.run is not None:
        takeovers = _takeover_errors(Path(args.run), args.task, estimate)
        print(f"{len(takeovers)} takeovers in {args.run}")
    out = plot_roa_slice(
        problem, estimate, report.to_json(), Path(args.output), takeovers=takeovers,
        predicted=predicted, predicted_report=None if lookahead is None else lookahead.to_json(),
    )  # fmt: skip
    print(f"wrote {out}")
    return 0


def cmd_plot(args: argparse.Namespace) -> int:
    from clients.plotting import load_eval_curves, plot_safety, plot_success

    if args.safety:
        out = plot_safety([Path(p) for p in args.run_dirs], Path(args.output))
        print(f"wrote {out}")
        return 0
    if len(args.run_dirs) == 1 and _is_job_id(args.run_dirs[0]):
        with _client(args) as client:
            png = client.plot(args.run_dirs[0])
        out = Path(args.output)
        out.parent.mkdir(parents=True, exist_ok=True)
        out.write_bytes(png)
        print(f"wrote {out}")
        return 0
    curves = load_eval_curves([Path(p) for p in args.run_dirs])
    out = plot_success(curves, Path(args.output))
    for c in curves:
        print(
            f"{c.task} {c.method}: {len(c.seeds)} seed(s), final success "
            f"{c.mean[-1]:.2f} +- {c.std[-1]:.2f} at {c.env_steps[-1]} env steps"
        )
    print(f"wrote {out}")
    return 0


def _url(args: argparse.Namespace) -> str:
    from service.settings import DEFAULT_URL

    return str(args.url or os.environ.get("SHEPHERD_URL") or DEFAULT_URL)


def _client(args: argparse.Namespace) -> Any:
    from clients.client import ShepherdClient

    token_file = Path(args.token_file) if args.token_file else None
    return ShepherdClient(_url(args), token_file=token_file)


def cmd_serve(args: argparse.Namespace) -> int:
    from service.api import serve
    from service.settings import ServiceSettings, default_data_dir, service_token
    from service.store import exclusive_data_dir

    data_dir = Path(args.data_dir) if args.data_dir else default_data_dir()
    token_file = Path(args.token_file) if args.token_file else None
    values: dict[str, Any] = {
        "data_dir": data_dir,
        "token": service_token(token_file, data_dir),
        "host": args.host,
        "port": args.port,
        "open_reads": args.open_reads,
        "guide_modules": tuple(args.guide_module),
        "workers": args.workers,
        "worker_listen": tuple(args.worker_listen),
    }
    if args.max_jobs is not None:
        values["max_jobs"] = args.max_jobs
    settings = ServiceSettings.build(**values)
    with exclusive_data_dir(data_dir):
        pass  # refused here in one line, rather than by uvicorn's startup with a traceback
    where = (
        "$SHEPHERD_TOKEN" if os.environ.get("SHEPHERD_TOKEN") else token_file or data_dir / "token"
    )
    remote = (
        f"remote workers on {', '.join(settings.worker_listen)}"
        if settings.worker_listen
        else "no remote workers"
    )
    print(
        f"shepherd service on http://{settings.host}:{settings.port}: data in {data_dir}, "
        f"token in {where}, {settings.max_jobs} job(s) at once, {settings.workers} local "
        f"worker(s) per job by default, {remote}",
        flush=True,
    )
    serve(settings)
    return 0


def _job_line(job: dict[str, Any]) -> str:
    spec, p = job["spec"], job["progress"]
    success = "-" if p["success_rate"] is None else f"{p['success_rate']:.2f}"
    reason = f" ({job['reason']})" if job.get("reason") else ""
    return (
        f"{job['id']}  {job['status']:<9}  {spec['task']} {spec['method']} seed {spec['seed']}  "
        f"{p['env_steps']}/{p['total_steps']} steps  success {success}{reason}"
    )


def cmd_submit(args: argparse.Namespace) -> int:
    from service.experiment import parse_list
    from service.jobs import DEFAULT_JOB

    if args.config is not None:
        base = TrainConfig.build(_read_config(args.config))
    else:
        base = TrainConfig.build(DEFAULT_JOB if args.task is None else {})
    cfg = base.with_overrides(_train_overrides(args))  # refused here, as train would
    seeds = [cfg.seed]
    if args.seeds is not None:
        try:
            seeds = [int(s) for s in parse_list(args.seeds, "seeds")]
        except ValueError:
            raise ConfigError(f"--seeds must be integers, got '{args.seeds}'") from None
    specs = [cfg.with_overrides({"seed": s}) for s in seeds]
    with _client(args) as client:
        for spec in specs:
            key = args.idempotency_key
            if key and len(specs) > 1:
                key = f"{key}/seed={spec.seed}"  # one key per job, each retry-safe
            job = client.submit(spec.model_dump(mode="json"), key, args.workers)
            print(f"submitted {_job_line(job)}")
    return 0


def cmd_status(args: argparse.Namespace) -> int:
    with _client(args) as client:
        if args.watch:
            return _watch(client, args.job)
        if args.job is None:
            page = client.jobs(status=args.filter, limit=args.limit)
            for job in page["items"]:
                print(_job_line(job))
            print(f"{page['total']} job(s)" + (f" {args.filter}" if args.filter else ""))
            return 0
        job = client.job(args.job)
        p = job["progress"]
        print(_job_line(job))
        for key in DETAIL_KEYS:
            if p[key] is not None:
                print(f"  {key}: {p[key]}")
        return 0


def _watch(client: Any, job_id: str | None) -> int:
    """A rich progress bar per job, until every watched job has ended."""
    import time

    from rich.progress import BarColumn, MofNCompleteColumn, TextColumn, TimeRemainingColumn
    from rich.progress import Progress as Bars

    if job_id is not None:
        jobs = [client.job(job_id)]
    else:
        jobs = [j for j in client.jobs(limit=500)["items"] if j["status"] in ACTIVE]
        if not jobs:
            print("no queued or running jobs")
            return 0
    columns = (
        TextColumn("{task.description}"),
        BarColumn(),
        MofNCompleteColumn(),
        TextColumn("{task.fields[state]}"),
        TimeRemainingColumn(),
    )
    with Bars(*columns) as bars:
        ids = {
            j["id"]: bars.add_task(
                f"{j['id']} {j['spec']['task']} {j['spec']['method']} seed {j['spec']['seed']}",
                total=j["progress"]["total_steps"],
                state=j["status"],
            )
            for j in jobs
        }
        while True:
            jobs = [client.job(i) for i in ids]
            for j in jobs:
                p = j["progress"]
                success = "" if p["success_rate"] is None else f" success {p['success_rate']:.2f}"
                bars.update(ids[j["id"]], completed=p["env_steps"], state=j["status"] + success)
            if all(j["status"] not in ACTIVE for j in jobs):
                break
            time.sleep(1.0)
    for j in jobs:
        print(_job_line(j))
    return 1 if any(j["status"] == "failed" for j in jobs) else 0


ACTIVE = ("queued", "running", "stopping")
STATUSES = ("queued", "running", "stopping", "succeeded", "failed", "stopped")
DETAIL_KEYS = (
    "steps_per_second",
    "eta_seconds",
    "success_rate_at",
    "bc_loss",
    "qfilter_fraction",
    "takeover_fraction",
    "safety_violations",
    "live_workers",
)


def cmd_metrics(args: argparse.Namespace) -> int:
    with _client(args) as client:
        for row in client.metrics(args.job, kind=args.kind, after_step=args.after_step):
            print(json.dumps(row))
    return 0


def cmd_stop(args: argparse.Namespace) -> int:
    with _client(args) as client:
        print(_job_line(client.stop(args.job)))
    return 0


def cmd_resume(args: argparse.Namespace) -> int:
    with _client(args) as client:
        print(_job_line(client.resume(args.job)))
    return 0


def cmd_workers(args: argparse.Namespace) -> int:
    with _client(args) as client:
        answer = client.workers()
    for w in answer["workers"]:
        if w["kind"] == "job-process":
            print(f"{w['kind']}  job {w['job_id']}  pid {w['pid']}")
            continue
        where = "remote" if w["pid"] is None else f"pid {w['pid']}"
        state = "live" if w["live"] else f"lost ({w['lost']})"
        print(
            f"  simulator {w['worker_id']}  job {w['job_id']}  {where}  {state}  "
            f"{w['episodes']} episodes"
        )
    processes = sum(w["kind"] == "job-process" for w in answer["workers"])
    live = sum(w["kind"] == "simulator" and w["live"] for w in answer["workers"])
    print(
        f"{len(answer['workers'])} worker(s) listed: {processes} job process(es), "
        f"{live} live simulator(s); {answer['note']}"
    )
    return 0


def cmd_worker_token(args: argparse.Namespace) -> int:
    from service.protocol import JobToken

    with _client(args) as client:
        answer = client.worker_token(args.job)
    token = JobToken.loads(json.dumps(answer), f"the service's token for job '{args.job}'")
    try:
        out = token.write(Path(args.output))  # mode 0600: it admits workers to the job
    except OSError as exc:
        raise ConfigError(f"cannot write -o '{args.output}': {exc.strerror}") from None
    connect = answer["connect"][0] if answer["connect"] else "tcp/SERVICE_HOST:PORT"
    print(f"wrote {out}; on a worker machine: shepherd worker --connect {connect} "
          f"--token-file {out.name}  (0.0.0.0: the service's host)")  # fmt: skip
    return 0


def _is_job_id(target: str) -> bool:
    """A plot target shaped like a job id (``j`` and 12 hex digits) that names no existing
    path; anything else is a run directory, as ``shepherd plot RUN_DIR...`` always took."""
    return re.fullmatch(r"j[0-9a-f]{12}", target) is not None and not Path(target).exists()


def cmd_guide_eval(args: argparse.Namespace) -> int:
    from controllers.guides import Proficiency, resolve_guide
    from controllers.tasks import GymTask
    from service.guide_eval import evaluate_guide

    proficiency = Proficiency(args.gain_scale, args.noise, args.random_prob)
    guide = resolve_guide(args.task, args.guide, proficiency)
    task = GymTask(args.task)
    if args.episodes < 1:
        raise ConfigError("--episodes must be at least 1")
    report = evaluate_guide(task, guide, args.episodes)
    degraded = "" if proficiency.is_perfect else f" (degraded: {proficiency})"
    print(
        f"{report.task}, guide {report.guide}{degraded}: success rate "
        f"{report.success_rate:.2f} on {report.episodes} test pairs, mean return "
        f"{report.mean_return:.1f}, discounted return {report.discounted_return:.2f}"
    )
    return 0


def cmd_experiment(args: argparse.Namespace) -> int:
    from clients.figures import render
    from service.experiment import (
        GridSpec,
        build_cells,
        parse_list,
        parse_sweep,
        run_grid,
        validate_cells,
    )

    try:
        seeds = tuple(int(s) for s in parse_list(args.seeds, "seeds"))
    except ValueError:
        raise ConfigError(f"--seeds must be integers, got '{args.seeds}'") from None
    if args.steps < 1:
        raise ConfigError("--steps must be at least 1")
    sweep_key, sweep_values = parse_sweep(args.sweep) if args.sweep else (None, ())
    spec = GridSpec(
        tasks=tuple(parse_list(args.tasks, "tasks")),
        variants=tuple(parse_list(args.methods, "methods")),
        seeds=seeds,
        steps=args.steps,
        eval_every=args.eval_every,
        settings=_parse_sets(args.set),
        sweep_key=sweep_key,
        sweep_values=sweep_values,
    )
    out = Path(args.out)
    cells = build_cells(spec, out)
    states = validate_cells(cells)
    failed: list[Any] = []
    if not args.figures_only:
        from tqdm import tqdm

        from service.experiment import write_spec

        write_spec(spec, out)
        parallel = args.parallel or len(os.sched_getaffinity(0))
        if parallel < 1:
            raise ConfigError("--parallel must be at least 1")
        complete = sum(s == "complete" for s in states.values())
        print(
            f"experiment {out}: {len(cells)} runs ({complete} complete), {parallel} at once; "
            f"logs beside each run directory"
        )
        with tqdm(
            total=sum(c.cfg.steps for c in cells),
            unit="step",
            dynamic_ncols=True,
            disable=args.no_progress,
            desc="grid env steps",
        ) as bar:

            def show(p: Any) -> None:
                bar.update(p.done - bar.n)
                bar.set_postfix_str(
                    f"{len(p.running)} running, {len(p.finished)} done"
                    + (f", {len(p.failed)} failed" if p.failed else "")
                )

            failed = run_grid(cells, parallel, on_update=show, on_event=tqdm.write)
    for line in render(spec, cells, out):
        print(line)
    if failed:
        print(
            f"{len(failed)} run(s) failed: "
            + "; ".join(f"{c.label} (see {c.log_path})" for c, _ in failed),
            file=sys.stderr,
        )
        return 1
    return 0


def _add_spec_flags(parser: argparse.ArgumentParser) -> None:
    """The job spec's flags, shared by ``train`` and ``submit``."""
    parser.add_argument("--task", help="gymnasium env id, e.g. FetchPush-v4")
    parser.add_argument("--method", help="none (default), linear, naive or qfilter")
    parser.add_argument(
        "--guide",
        help="guide by import path package.module:name (default: the task's built-in guide)",
    )
    parser.add_argument("--steps", type=int, help="total env steps")
    parser.add_argument("--seed", type=int)
    parser.add_argument("--eval-every", type=int, help="evaluate every N env steps (paper: 20000)")
    parser.add_argument(
        "--threads", type=int, help="torch threads for training (default 1; 0: torch decides)"
    )
    parser.add_argument(
        "--overlap",
        action="store_true",
        help="collect the next round in a child process while this one trains "
        "(faster on 2+ cores; episodes come from an actor one round staler than the paper's)",
    )
    parser.add_argument(
        "--supervisor",
        choices=("on", "off"),
        help="the guide takes over near the edge of its estimated region of attraction "
        "(tasks with a model: CartPoleGoal-v0)",
    )
    parser.add_argument(
        "--config",
        metavar="FILE",
        help="a JSON job spec (any config fields; '-' reads stdin); the other flags override it",
    )
    parser.add_argument(
        "--set",
        action="append",
        default=[],
        metavar="KEY=VALUE",
        help="any config field, e.g. --set td3.gamma=0.95 (repeatable)",
    )


def _add_service_flags(parser: argparse.ArgumentParser) -> None:
    parser.add_argument(
        "--url", help="the service (default $SHEPHERD_URL, else http://127.0.0.1:8000)"
    )
    parser.add_argument(
        "--token-file",
        help="bearer token file (default $SHEPHERD_TOKEN, else the token shepherd serve wrote "
        "in $SHEPHERD_HOME or ~/.shepherd)",
    )


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="shepherd", description=__doc__.splitlines()[0])
    sub = parser.add_subparsers(dest="command", required=True)

    train = sub.add_parser(
        "train", help="train TD3 + HER on a task (default: a short FetchReach run)"
    )
    _add_spec_flags(train)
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
    train.set_defaults(func=cmd_train)

    worker = sub.add_parser(
        "worker", help="a simulator worker: run episodes for a learner over Zenoh"
    )
    from clients.worker import add_arguments

    add_arguments(worker)
    worker.set_defaults(func=cmd_worker)

    router = sub.add_parser(
        "router", help="a Zenoh router for a learner and workers on several machines"
    )
    from clients import router as router_module

    router_module.add_arguments(router)
    router.set_defaults(func=cmd_router)

    guide = sub.add_parser("guide", help="guiding controllers")
    guide_sub = guide.add_subparsers(dest="guide_command", required=True)
    guide_eval = guide_sub.add_parser("eval", help="a guide's success rate on the test set")
    guide_eval.add_argument("--task", required=True, help="gymnasium env id")
    guide_eval.add_argument("--guide", help="package.module:name (default: the built-in guide)")
    guide_eval.add_argument("--episodes", type=int, default=100, help="test pairs (default 100)")
    guide_eval.add_argument("--gain-scale", type=float, default=1.0, help="proficiency: gain")
    guide_eval.add_argument("--noise", type=float, default=0.0, help="proficiency: noise std")
    guide_eval.add_argument(
        "--random-prob", type=float, default=0.0, help="proficiency: probability of a random action"
    )
    guide_eval.set_defaults(func=cmd_guide_eval)

    roa = sub.add_parser("roa", help="the guide's region of attraction")
    roa_sub = roa.add_subparsers(dest="roa_command", required=True)
    roa_est = roa_sub.add_parser(
        "estimate", help="estimate it (cached) and draw a 2-D slice with sampled trajectories"
    )
    roa_est.add_argument("--task", required=True, help="a task with a model: CartPoleGoal-v0")
    roa_est.add_argument("-o", "--output", default="roa.png", help="PNG file to write")
    roa_est.add_argument("--starts", type=int, help="IPOPT starts (default 24)")
    roa_est.add_argument(
        "--samples",
        type=int,
        help="states simulated to check the estimate and to measure its conservatism "
        "(default 200 and 600)",
    )
    roa_est.add_argument(
        "--lookahead",
        type=int,
        help="guide steps the estimate looks ahead on the model (default 100, as "
        "supervisor.lookahead; 0: the level set alone)",
    )
    roa_est.add_argument(
        "--run",
        metavar="RUN_DIR",
        help="also mark where the guide took over in this supervised run",
    )
    roa_est.set_defaults(func=cmd_roa_estimate)

    exp = sub.add_parser(
        "experiment",
        help="a grid of tasks x methods x seeds, run in parallel, with the paper's figures",
    )
    exp.add_argument("--tasks", required=True, help="comma-separated env ids")
    exp.add_argument(
        "--methods",
        required=True,
        help="comma-separated: none, linear, naive, "
        "qfilter, and the ablations qfilter-nobc, naive-qginit",
    )
    exp.add_argument("--seeds", default="0,1,2", help="comma-separated (default 0,1,2)")
    exp.add_argument("--steps", type=int, required=True, help="env steps per run")
    exp.add_argument("--out", required=True, help="the grid's directory (rerun to resume)")
    exp.add_argument("--eval-every", type=int, help="evaluate every N env steps (paper: 20000)")
    exp.add_argument("--parallel", type=int, help="runs at once (default: one per core)")
    exp.add_argument(
        "--sweep",
        metavar="KEY=V1,V2,...",
        help="one more grid axis, e.g. guidance.noise_std=0,0.2,0.5 for a guide-proficiency sweep",
    )
    exp.add_argument(
        "--set",
        action="append",
        default=[],
        metavar="KEY=VALUE",
        help="a config field for every run (repeatable)",
    )
    exp.add_argument(
        "--figures-only",
        action="store_true",
        help="render the figures from what the runs hold now; train nothing",
    )
    exp.add_argument("--no-progress", action="store_true", help="no progress bar")
    exp.set_defaults(func=cmd_experiment)

    serve = sub.add_parser("serve", help="run the REST service (jobs that survive restarts)")
    serve.add_argument("--host", default="127.0.0.1", help="address (default 127.0.0.1)")
    serve.add_argument("--port", type=int, default=8000, help="port (default 8000)")
    serve.add_argument(
        "--data-dir", help="job store and run directories (default $SHEPHERD_HOME or ~/.shepherd)"
    )
    serve.add_argument("--max-jobs", type=int, help="job processes at once (default: one per core)")
    serve.add_argument(
        "--open-reads", action="store_true", help="serve GET endpoints without the token"
    )
    serve.add_argument(
        "--guide-module",
        action="append",
        default=[],
        metavar="PACKAGE",
        help="jobs may name guides by import path from this package or module (repeatable; "
        "default none: the import runs its code in the service)",
    )
    serve.add_argument(
        "--token-file",
        help="read the token here (default $SHEPHERD_TOKEN, else DATA_DIR/token, made if missing)",
    )
    serve.add_argument(
        "--workers",
        type=int,
        default=1,
        help="local simulator worker processes per job whose spec asks for none (default 1; "
        "0: each job collects in its own process)",
    )
    serve.add_argument(
        "--worker-listen",
        action="append",
        default=[],
        metavar="ENDPOINT",
        help="run a Zenoh router here for remote workers, e.g. tcp/0.0.0.0:7447 "
        "(repeatable); they join jobs with workers (shepherd worker-token JOB)",
    )
    serve.set_defaults(func=cmd_serve)

    submit = sub.add_parser("submit", help="submit training jobs to the service")
    _add_spec_flags(submit)
    submit.add_argument("--seeds", help="comma-separated: one job per seed, e.g. 0,1,2")
    submit.add_argument(
        "--idempotency-key", help="resubmitting with the same key makes no second job"
    )
    submit.add_argument(
        "--workers",
        type=int,
        help="local simulator worker processes per job (0: in the job process; default: the "
        "service's --workers); the episodes are the same",
    )
    _add_service_flags(submit)
    submit.set_defaults(func=cmd_submit)

    status = sub.add_parser("status", help="jobs and their progress")
    status.add_argument("job", nargs="?", metavar="JOB", help="one job (default: all)")
    status.add_argument("--watch", action="store_true", help="progress bars until the jobs end")
    status.add_argument("--filter", choices=STATUSES, help="only jobs in this status")
    status.add_argument("--limit", type=int, default=50, help="jobs listed (default 50)")
    _add_service_flags(status)
    status.set_defaults(func=cmd_status)

    metrics = sub.add_parser("metrics", help="a job's metrics rows as JSON lines")
    metrics.add_argument("job", metavar="JOB")
    metrics.add_argument("--kind", choices=["train", "eval"], help="only rows of this kind")
    metrics.add_argument("--after-step", type=int, default=0, help="rows after this env step")
    _add_service_flags(metrics)
    metrics.set_defaults(func=cmd_metrics)

    stop = sub.add_parser("stop", help="stop a job; it keeps its last checkpoint")
    stop.add_argument("job", metavar="JOB")
    _add_service_flags(stop)
    stop.set_defaults(func=cmd_stop)

    resume = sub.add_parser(
        "resume", help="queue a stopped or failed job again, from its last checkpoint"
    )
    resume.add_argument("job", metavar="JOB")
    _add_service_flags(resume)
    resume.set_defaults(func=cmd_resume)

    workers = sub.add_parser("workers", help="what trains now: job processes and their workers")
    _add_service_flags(workers)
    workers.set_defaults(func=cmd_workers)

    token = sub.add_parser(
        "worker-token", help="a job's token file, for a remote shepherd worker to join it"
    )
    token.add_argument("job", metavar="JOB")
    token.add_argument("-o", "--output", default="job.token", help="file to write (mode 0600)")
    _add_service_flags(token)
    token.set_defaults(func=cmd_worker_token)

    plot = sub.add_parser("plot", help="plot success rate against env steps")
    plot.add_argument(
        "run_dirs", nargs="+", metavar="RUN_DIR|JOB", help="run directories, or one service job"
    )
    plot.add_argument("-o", "--output", default="success.png", help="PNG file to write")
    _add_service_flags(plot)
    plot.add_argument(
        "--safety",
        action="store_true",
        help="test success, takeover fraction and unsafe training episodes, one line per run",
    )
    plot.set_defaults(func=cmd_plot)
    return parser


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    try:
        return int(args.func(args))
    except USER_ERRORS as exc:
        print(f"shepherd: error: {exc}", file=sys.stderr)
        return 2
    except TrainingDiverged as exc:
        print(f"shepherd: error: training diverged: {exc}", file=sys.stderr)
        return 1
    except ServiceError as exc:
        print(f"shepherd: error: {exc}", file=sys.stderr)
        return 2 if exc.status is not None and exc.status < 500 else 1

    except KeyboardInterrupt:
        print(
            "shepherd: interrupted; continue with 'shepherd train --resume RUN_DIR'",
            file=sys.stderr,
        )
        return 130


if __name__ == "__main__":
    sys.exit(main())
