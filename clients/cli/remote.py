"""``shepherd worker`` and ``shepherd router``: a simulator worker that runs episodes for
a learner over Zenoh, and a Zenoh router for learners and workers on several machines.
Their flags live beside their code, in ``clients/worker.py`` and ``clients/router.py``."""

from __future__ import annotations

import argparse
from typing import Any

from agent.config import ConfigError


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


def add_commands(sub: Any) -> None:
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
