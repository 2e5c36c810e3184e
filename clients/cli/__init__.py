"""``shepherd``: train, resume and plot from the command line, and serve and use the service.

User mistakes (an unknown task, a bad setting, a foreign run directory) end with one
line naming the problem and exit status 2; nothing stored is touched.
"""

from __future__ import annotations

import argparse
import sys

import supervisor.estimators  # noqa: F401  (the built-in estimators' settings: a config needs them)
from agent.training import TrainingDiverged
from clients.cli import eval as policy_eval
from clients.cli import experiment, export, guide, jobs, plot, remote, report, roa, serve, train
from clients.cli.errors import USER_ERRORS, failure_of
from clients.client import ServiceError


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="shepherd", description=__doc__.splitlines()[0])
    sub = parser.add_subparsers(dest="command", required=True)
    # Each group adds its commands, in the order `shepherd --help` lists them.
    groups = (train, remote, guide, roa, experiment, report, serve, jobs, plot, export, policy_eval)
    for group in groups:
        group.add_commands(sub)
    return parser


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    try:
        return int(args.func(args))
    except (*USER_ERRORS, TrainingDiverged) as exc:
        failure = failure_of(exc)
        print(f"shepherd: error: {failure.reason}", file=sys.stderr)
        return failure.exit_status
    except ServiceError as exc:
        print(f"shepherd: error: {exc}", file=sys.stderr)
        return 2 if exc.status is not None and exc.status < 500 else 1

    except KeyboardInterrupt as exc:
        print(f"shepherd: {failure_of(exc).reason}", file=sys.stderr)
        return 130
