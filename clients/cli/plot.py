"""``shepherd plot``: success rate against env steps from run directories (seeds of a
method as mean +- 1 std), their safety figures, or the service's plot of one job."""

from __future__ import annotations

import argparse
import re
from pathlib import Path
from typing import Any

from clients.cli.connection import add_service_flags, client_for


def cmd_plot(args: argparse.Namespace) -> int:
    from clients.plotting import load_eval_curves, plot_safety, plot_success

    if args.safety:
        out = plot_safety([Path(p) for p in args.run_dirs], Path(args.output))
        print(f"wrote {out}")
        return 0
    if len(args.run_dirs) == 1 and _is_job_id(args.run_dirs[0]):
        with client_for(args) as client:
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


def _is_job_id(target: str) -> bool:
    """A plot target shaped like a job id (``j`` and 12 hex digits) that names no existing
    path; anything else is a run directory, as ``shepherd plot RUN_DIR...`` always took."""
    return re.fullmatch(r"j[0-9a-f]{12}", target) is not None and not Path(target).exists()


def add_commands(sub: Any) -> None:
    plot = sub.add_parser("plot", help="plot success rate against env steps")
    plot.add_argument(
        "run_dirs", nargs="+", metavar="RUN_DIR|JOB", help="run directories, or one service job"
    )
    plot.add_argument("-o", "--output", default="success.png", help="PNG file to write")
    add_service_flags(plot)
    plot.add_argument(
        "--safety",
        action="store_true",
        help="test success, takeover fraction and unsafe training episodes, one line per run",
    )
    plot.set_defaults(func=cmd_plot)
