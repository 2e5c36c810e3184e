"""The job spec on the command line: ``train``'s and ``submit``'s flags, ``--set`` and
``--config``, and how they become the settings of a ``TrainConfig``."""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path
from typing import Any

from agent import guidance
from agent.config import ConfigError


def _parse_value(text: str) -> Any:
    try:
        return json.loads(text)
    except json.JSONDecodeError:
        return text


def parse_sets(pairs: list[str]) -> dict[str, Any]:
    """``--set KEY=VALUE`` pairs as settings; a value is JSON when it parses as JSON."""
    out: dict[str, Any] = {}
    for pair in pairs:
        key, sep, value = pair.partition("=")
        if not sep or not key:
            raise ConfigError(f"--set expects KEY=VALUE, got '{pair}'")
        out[key.strip()] = _parse_value(value)
    return out


def train_overrides(args: argparse.Namespace) -> dict[str, Any]:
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
    overrides.update(parse_sets(args.set))
    return overrides


def read_config(source: str) -> dict[str, Any]:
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


def add_spec_flags(parser: argparse.ArgumentParser) -> None:
    """The job spec's flags, shared by ``train`` and ``submit``."""
    parser.add_argument("--task", help="gymnasium env id, e.g. FetchPush-v4")
    parser.add_argument(
        "--method",
        help=f"one of {', '.join(guidance.method_names())} (default none; "
        f"{guidance.GUIDED_DEFAULT_METHOD} with --guide)",
    )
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
        help="the guide (--guide's, else the task's built-in; another: --set "
        "supervisor.guide=pkg.mod:name) takes over near the edge of its estimated region of "
        "attraction",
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
