"""``shepherd experiment``: a grid of tasks x methods x seeds (and a sweep), each cell a
``shepherd train`` child, run in parallel and resumed on a rerun, then the paper's figures."""

from __future__ import annotations

import argparse
import contextlib
import os
import signal
import sys
import threading
from collections.abc import Iterator
from pathlib import Path
from typing import Any

from agent import guidance
from agent.config import ConfigError
from clients.cli.spec import parse_sets


@contextlib.contextmanager
def _sigterm_as_interrupt() -> Iterator[None]:
    """SIGTERM (``kill``, a scheduler's stop) ends the grid as Ctrl-C does: its children
    are stopped with their checkpoints instead of being left to train on their own."""
    if threading.current_thread() is not threading.main_thread():
        yield  # signal handlers belong to the main thread
        return
    previous = signal.signal(signal.SIGTERM, signal.default_int_handler)
    try:
        yield
    finally:
        signal.signal(signal.SIGTERM, previous)


def placement(address: str | None, out: Path) -> tuple[Any, str]:
    """The grid's launcher, and how the first line says where its cells run: this
    machine, or the Ray cluster at ``address``, whose nodes must all write ``out``."""
    if not address:
        return None, ""
    from service.placement.ray_cluster import RayLauncher, check_storage, describe_cluster

    launcher = RayLauncher(address)
    check_storage(out, "--out")
    return launcher, f", placed by {describe_cluster(address)}"


def cmd_experiment(args: argparse.Namespace) -> int:
    from clients.figures import render
    from service.runs.experiment import (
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
        settings=parse_sets(args.set),
        sweep_key=sweep_key,
        sweep_values=sweep_values,
    )
    out = Path(args.out)
    cells = build_cells(spec, out)
    states = validate_cells(cells)
    failed: list[Any] = []
    if not args.figures_only:
        from tqdm import tqdm

        from service.runs.experiment import write_spec

        launcher, where = placement(args.ray, out)
        write_spec(spec, out)
        # On a cluster every cell is handed to Ray at once, and Ray runs what fits.
        parallel = args.parallel or (len(cells) if args.ray else len(os.sched_getaffinity(0)))
        if parallel < 1:
            raise ConfigError("--parallel must be at least 1")
        complete = sum(s == "complete" for s in states.values())
        print(
            f"experiment {out}: {len(cells)} runs ({complete} complete), {parallel} at once"
            f"{where}; logs beside each run directory"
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

            with _sigterm_as_interrupt():
                failed = run_grid(
                    cells, parallel, on_update=show, on_event=tqdm.write, launcher=launcher
                )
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


def add_commands(sub: Any) -> None:
    exp = sub.add_parser(
        "experiment",
        help="a grid of tasks x methods x seeds, run in parallel, with the paper's figures",
    )
    exp.add_argument("--tasks", required=True, help="comma-separated env ids")
    exp.add_argument(
        "--methods",
        required=True,
        help="comma-separated, of: " + ", ".join(guidance.variant_names()),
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
    exp.add_argument(
        "--ray",
        metavar="ADDRESS",
        default=os.environ.get("SHEPHERD_RAY_ADDRESS"),
        help="run the cells on this Ray cluster (auto: the one started on this machine; "
        "default $SHEPHERD_RAY_ADDRESS, else this machine); --out must be on a filesystem "
        "every node shares",
    )
    exp.add_argument("--no-progress", action="store_true", help="no progress bar")
    exp.set_defaults(func=cmd_experiment)
