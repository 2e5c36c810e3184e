"""``shepherd serve``: the REST service, its job store and job processes, in the
foreground until Ctrl-C."""

from __future__ import annotations

import argparse
import os
from pathlib import Path
from typing import Any


def cmd_serve(args: argparse.Namespace) -> int:
    from service.rest import serve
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
        "task_modules": tuple(args.task_module),
        "workers": args.workers,
        "worker_listen": tuple(args.worker_listen),
        "storage": Path(args.storage) if args.storage else None,
        "ray_address": args.ray or None,
    }
    for name in ("max_jobs", "max_workers_per_job", "max_workers_total"):
        if getattr(args, name) is not None:
            values[name] = getattr(args, name)
    settings = ServiceSettings.build(**values)
    with exclusive_data_dir(data_dir):
        pass  # refused here in one line, rather than by uvicorn's startup with a traceback
    placed = f"{settings.max_jobs} job(s) at once"
    if settings.ray_address is not None:
        placed = join_cluster(settings.ray_address, settings.runs_root)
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
        f"token in {where}, {placed}, {settings.workers} local "
        f"worker(s) per job by default, {remote}",
        flush=True,
    )
    print(f"dashboard: {login_url(settings)}", flush=True)
    serve(settings)
    return 0


def join_cluster(address: str, storage: Path) -> str:
    """Join the Ray cluster and check that every node writes the storage path (each in
    one line if not); how the first line says where jobs run."""
    from service.placement.ray_cluster import check_storage, connect, describe_cluster

    connect(address)
    check_storage(storage)
    return f"jobs placed by {describe_cluster(address)}"


def login_url(settings: Any) -> str:
    """The dashboard's address with the token, which the page exchanges for a session."""
    host = settings.host
    if host in ("0.0.0.0", "::"):
        host = "127.0.0.1"  # where a browser on this machine reaches it
    elif ":" in host:
        host = f"[{host}]"
    return f"http://{host}:{settings.port}/?token={settings.token.get_secret_value()}"


def add_commands(sub: Any) -> None:
    serve = sub.add_parser("serve", help="run the REST service (jobs that survive restarts)")
    serve.add_argument("--host", default="127.0.0.1", help="address (default 127.0.0.1)")
    serve.add_argument("--port", type=int, default=8000, help="port (default 8000)")
    serve.add_argument(
        "--data-dir", help="job store and run directories (default $SHEPHERD_HOME or ~/.shepherd)"
    )
    serve.add_argument("--max-jobs", type=int, help="job processes at once (default: one per core)")
    serve.add_argument(
        "--max-workers-per-job",
        type=int,
        help="local simulator workers one job may ask for (default: one per core, at least 2)",
    )
    serve.add_argument(
        "--max-workers-total",
        type=int,
        help="local simulator workers of all running jobs together; a queued job waits until "
        "its workers fit (default: twice the per-job cap)",
    )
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
        "--task-module",
        action="append",
        default=[],
        metavar="PACKAGE",
        help="jobs may name tasks by import path (PACKAGE.module:EnvId-v0) from this package "
        "or module (repeatable; default none: the import runs its code in the service)",
    )
    serve.add_argument(
        "--token-file",
        help="read the token here (default $SHEPHERD_TOKEN, else DATA_DIR/token, made if missing)",
    )
    serve.add_argument(
        "--workers",
        type=int,
        default=0,
        help="local simulator worker processes per job whose spec asks for none (default 0: "
        "each job collects in its own process, as shepherd train does)",
    )
    serve.add_argument(
        "--worker-listen",
        action="append",
        default=[],
        metavar="ENDPOINT",
        help="run a Zenoh router here for remote workers, e.g. tcp/0.0.0.0:7447 "
        "(repeatable); they join jobs with workers (shepherd worker-token JOB)",
    )
    serve.add_argument(
        "--ray",
        metavar="ADDRESS",
        default=os.environ.get("SHEPHERD_RAY_ADDRESS"),
        help="run the jobs on this Ray cluster (auto: the one started on this machine; "
        "default $SHEPHERD_RAY_ADDRESS, else this machine); Ray queues what does not fit",
    )
    serve.add_argument(
        "--storage",
        metavar="PATH",
        help="the jobs' run directories and logs (default the data directory); with --ray, "
        "a filesystem every node shares",
    )
    serve.set_defaults(func=cmd_serve)
