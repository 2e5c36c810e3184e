"""The service's job commands: ``submit``, ``status`` (and ``--watch``), ``metrics``,
``stop``, ``resume``, ``workers`` and ``worker-token``; one line per job."""

from __future__ import annotations

import argparse
import json
from pathlib import Path
from typing import Any

from agent.config import ConfigError, TrainConfig
from clients.cli.connection import add_service_flags, client_for
from clients.cli.spec import add_spec_flags, read_config, train_overrides


def _job_line(job: dict[str, Any]) -> str:
    spec, p = job["spec"], job["progress"]
    success = "-" if p["success_rate"] is None else f"{p['success_rate']:.2f}"
    reason = f" ({job['reason']})" if job.get("reason") else ""
    return (
        f"{job['id']}  {job['status']:<9}  {spec['task']} {spec['method']} seed {spec['seed']}  "
        f"{p['env_steps']}/{p['total_steps']} steps  success {success}{reason}"
    )


def cmd_submit(args: argparse.Namespace) -> int:
    from service.runs.compose import DEFAULT_JOB
    from service.runs.experiment import parse_list

    if args.config is not None:
        base = TrainConfig.build(read_config(args.config))
    else:
        base = TrainConfig.build(DEFAULT_JOB if args.task is None else {})
    cfg = base.with_overrides(train_overrides(args))  # refused here, as train would
    seeds = [cfg.seed]
    if args.seeds is not None:
        try:
            seeds = [int(s) for s in parse_list(args.seeds, "seeds")]
        except ValueError:
            raise ConfigError(f"--seeds must be integers, got '{args.seeds}'") from None
    specs = [cfg.with_overrides({"seed": s}) for s in seeds]
    with client_for(args) as client:
        for spec in specs:
            key = args.idempotency_key
            if key and len(specs) > 1:
                key = f"{key}/seed={spec.seed}"  # one key per job, each retry-safe
            job = client.submit(spec.model_dump(mode="json"), key, args.workers)
            print(f"submitted {_job_line(job)}")
    return 0


def cmd_status(args: argparse.Namespace) -> int:
    with client_for(args) as client:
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
                bars.update(ids[j["id"]], completed=p["env_steps"], state=_watch_state(j))
            if all(j["status"] not in ACTIVE for j in jobs):
                break
            time.sleep(1.0)
    for j in jobs:
        print(_job_line(j))
    return 1 if any(j["status"] == "failed" for j in jobs) else 0


def _watch_state(job: dict[str, Any]) -> str:
    """The status, and the phase before training (a Q^G fit, an RoA calibration) or the
    latest test success."""
    p = job["progress"]
    state = job["status"]
    if p.get("phase") not in (None, "training"):
        of = "" if p.get("phase_total") is None else f"/{p['phase_total']}"
        state += f" {p['phase']} {p.get('phase_done') or 0}{of}"
    elif p["success_rate"] is not None:
        state += f" success {p['success_rate']:.2f}"
    return state


ACTIVE = ("queued", "running", "stopping")
STATUSES = ("queued", "running", "stopping", "succeeded", "failed", "stopped")
DETAIL_KEYS = (
    "phase",
    "phase_done",
    "phase_total",
    "phase_eta_seconds",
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
    with client_for(args) as client:
        for row in client.metrics(args.job, kind=args.kind, after_step=args.after_step):
            print(json.dumps(row))
    return 0


def cmd_stop(args: argparse.Namespace) -> int:
    with client_for(args) as client:
        print(_job_line(client.stop(args.job)))
    return 0


def cmd_resume(args: argparse.Namespace) -> int:
    with client_for(args) as client:
        print(_job_line(client.resume(args.job)))
    return 0


def cmd_workers(args: argparse.Namespace) -> int:
    with client_for(args) as client:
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
    from service.transport.keys import JobToken

    with client_for(args) as client:
        answer = client.worker_token(args.job)
    token = JobToken.loads(json.dumps(answer), f"the service's token for job '{args.job}'")
    try:
        out = token.write(Path(args.output))  # mode 0600: it admits workers to the job
    except OSError as exc:
        raise ConfigError(f"cannot write -o '{args.output}': {exc.strerror}") from None
    connect = answer["connect"][0] if answer["connect"] else "tcp/SERVICE_HOST:PORT"
    print(
        f"wrote {out}; on a worker machine: shepherd worker --connect {connect} "
        f"--token-file {out.name}  (0.0.0.0: the service's host)"
    )
    return 0


def add_commands(sub: Any) -> None:
    submit = sub.add_parser("submit", help="submit training jobs to the service")
    add_spec_flags(submit)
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
    add_service_flags(submit)
    submit.set_defaults(func=cmd_submit)

    status = sub.add_parser("status", help="jobs and their progress")
    status.add_argument("job", nargs="?", metavar="JOB", help="one job (default: all)")
    status.add_argument("--watch", action="store_true", help="progress bars until the jobs end")
    status.add_argument("--filter", choices=STATUSES, help="only jobs in this status")
    status.add_argument("--limit", type=int, default=50, help="jobs listed (default 50)")
    add_service_flags(status)
    status.set_defaults(func=cmd_status)

    metrics = sub.add_parser("metrics", help="a job's metrics rows as JSON lines")
    metrics.add_argument("job", metavar="JOB")
    metrics.add_argument("--kind", choices=["train", "eval"], help="only rows of this kind")
    metrics.add_argument("--after-step", type=int, default=0, help="rows after this env step")
    add_service_flags(metrics)
    metrics.set_defaults(func=cmd_metrics)

    stop = sub.add_parser("stop", help="stop a job; it keeps its last checkpoint")
    stop.add_argument("job", metavar="JOB")
    add_service_flags(stop)
    stop.set_defaults(func=cmd_stop)

    resume = sub.add_parser(
        "resume", help="queue a stopped or failed job again, from its last checkpoint"
    )
    resume.add_argument("job", metavar="JOB")
    add_service_flags(resume)
    resume.set_defaults(func=cmd_resume)

    workers = sub.add_parser("workers", help="what trains now: job processes and their workers")
    add_service_flags(workers)
    workers.set_defaults(func=cmd_workers)

    token = sub.add_parser(
        "worker-token", help="a job's token file, for a remote shepherd worker to join it"
    )
    token.add_argument("job", metavar="JOB")
    token.add_argument("-o", "--output", default="job.token", help="file to write (mode 0600)")
    add_service_flags(token)
    token.set_defaults(func=cmd_worker_token)
