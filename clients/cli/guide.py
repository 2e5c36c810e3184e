"""``shepherd guide eval``: a guiding controller's success rate on the task's test set,
at full or degraded proficiency."""

from __future__ import annotations

import argparse
from typing import Any

from agent.config import ConfigError


def cmd_guide_eval(args: argparse.Namespace) -> int:
    from controllers.guides import Proficiency, resolve_guide
    from controllers.tasks import GymTask
    from service.runs.guide_eval import evaluate_guide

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
        f"{report.mean_return:.1f}, discounted return {report.discounted_return:.2f}; "
        f"{report.describe_safety()}"
    )
    return 0


def add_commands(sub: Any) -> None:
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
