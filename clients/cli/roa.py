"""``shepherd roa estimate``: the guide's region of attraction on a task with a model,
cached, drawn as a 2-D slice with the guide's trajectories (and a run's takeovers)."""

from __future__ import annotations

import argparse
from pathlib import Path
from typing import TYPE_CHECKING, Any

from agent.config import ConfigError

if TYPE_CHECKING:
    from supervisor.estimators.model import ModelSupervisorConfig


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


def estimate_settings(args: argparse.Namespace) -> ModelSupervisorConfig:
    """The model-based estimate's settings that the flags give (its cache key)."""
    from supervisor.estimators.model import ModelSupervisorConfig

    settings: dict[str, int] = {}
    for flag, value, fields in (
        ("--starts", args.starts, ("starts",)),
        ("--samples", args.samples, ("check_samples", "conservatism_samples")),
        # Each after --samples, which it overrides for its own field.
        ("--check-samples", args.check_samples, ("check_samples",)),
        ("--conservatism-samples", args.conservatism_samples, ("conservatism_samples",)),
    ):
        if value is not None:
            if value < 1:
                raise ConfigError(f"{flag} must be at least 1")
            settings.update(dict.fromkeys(fields, value))
    if args.lookahead is not None and args.lookahead < 0:
        raise ConfigError("--lookahead must be 0 or more")
    return ModelSupervisorConfig.model_validate(
        settings if args.lookahead is None else {**settings, "lookahead": args.lookahead}
    )


def cmd_roa_estimate(args: argparse.Namespace) -> int:
    from clients.roa_plot import plot_roa_slice
    from service.runs.roa_store import load_or_estimate, load_or_measure_predicted
    from supervisor.models import model_problem

    cfg = estimate_settings(args)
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
        problem,
        estimate,
        report,
        Path(args.output),
        takeovers=takeovers,
        predicted=predicted,
        predicted_report=lookahead,
    )
    print(f"wrote {out}")
    return 0


def add_commands(sub: Any) -> None:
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
        "--check-samples",
        type=int,
        help="states simulated to check the estimate (as supervisor.check_samples; "
        "overrides --samples)",
    )
    roa_est.add_argument(
        "--conservatism-samples",
        type=int,
        help="states simulated to measure its conservatism (as "
        "supervisor.conservatism_samples; overrides --samples)",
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
