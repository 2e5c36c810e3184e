"""``shepherd plot``: success rate against env steps from run directories (seeds of a
method as mean +- 1 std), their safety figure per task (``--safety``: supervisor on
against off, seeds as mean +- 1 std), or the service's plot of one job."""

from __future__ import annotations

import argparse
import re
from pathlib import Path
from typing import Any

from clients.cli.connection import add_service_flags, client_for


def cmd_plot(args: argparse.Namespace) -> int:
    from clients.plotting import load_eval_curves, plot_success

    if args.safety:
        return _plot_safety(args)
    if len(args.run_dirs) == 1 and _is_job_id(args.run_dirs[0]):
        with client_for(args) as client:
            png = client.plot(args.run_dirs[0])
        out = Path(args.output or "success.png")
        out.parent.mkdir(parents=True, exist_ok=True)
        out.write_bytes(png)
        print(f"wrote {out}")
        return 0
    curves = load_eval_curves([Path(p) for p in args.run_dirs])
    out = plot_success(curves, Path(args.output or "success.png"))
    for c in curves:
        print(
            f"{c.task} {c.method}: {len(c.seeds)} seed(s), final success "
            f"{c.mean[-1]:.2f} +- {c.std[-1]:.2f} at {c.env_steps[-1]} env steps"
        )
    print(f"wrote {out}")
    return 0


def _plot_safety(args: argparse.Namespace) -> int:
    from clients.safety_figure import load_safety_curves, plot_safety_by_task, summary_lines

    curves = load_safety_curves([Path(p) for p in args.run_dirs])
    output = Path("safety.png" if args.output is None else args.output)
    written = plot_safety_by_task(curves, output)
    for line in summary_lines(curves):
        print(line)
    for out in written:
        print(f"wrote {out} and {out.with_suffix('.csv')}")
    return 0


def _is_job_id(target: str) -> bool:
    """A plot target shaped like a job id (``j`` and 12 hex digits) that names no existing
    path; anything else is a run directory, as ``shepherd plot RUN_DIR...`` always took."""
    return re.fullmatch(r"j[0-9a-f]{12}", target) is not None and not Path(target).exists()


def add_commands(sub: Any) -> None:
    plot = sub.add_parser("plot", help="plot success rate against env steps")
    plot.add_argument(
        "run_dirs", nargs="+", metavar="RUN_DIR|JOB", help="run directories, or one service job"
    )
    plot.add_argument(
        "-o",
        "--output",
        help="PNG file to write (default success.png; with --safety safety.png, one "
        "safety-TASK.png per task when there are several, each with its CSV beside it)",
    )
    add_service_flags(plot)
    plot.add_argument(
        "--safety",
        action="store_true",
        help="per task: test success (and the policy alone), unsafe training episodes so far "
        "and takeover fraction, supervisor on against off, mean +- 1 std over seeds; a folder "
        "that is no run directory stands for every run below it",
    )
    plot.set_defaults(func=cmd_plot)
