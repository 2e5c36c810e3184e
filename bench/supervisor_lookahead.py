"""The simulator as the supervisor's model, measured beside the learned risk critic.

Per task (FetchPush-v4 and FetchPickAndPlace-v4 by default), with the run defaults of
``supervisor.estimator=risk`` and seed 0:

1. The risk critic's first fit, as a supervised run gets it (from ``$SHEPHERD_CACHE/roa``,
   fitted there if need be), and the held-out perturbed guide rollouts its ``eps`` is
   chosen on, gathered again (they are seeded: the same rollouts).
2. Precision and recall of "this action leads to an unsafe step" on their (state, action)
   pairs (``supervisor.risk.held_out_pairs``): the critic's ``Q_risk(s, a) > eps``, and
   the simulator lookahead's verdict for each horizon in ``--horizons``. Each rollout is
   replayed action by action in a real environment, and at each pair the lookahead runs
   in it (``SimulatorEstimate.first_unsafe``, with the longest horizon asked for, up to
   the episode's end; a shorter horizon's verdict is the same lookahead cut short). The
   replay checks that every observation equals the recorded one: the lookahead leaves
   the environment exactly as it found it.
3. The cost: env steps per second of collection (an untrained actor with the run's
   exploration noise, ``service.runs.LocalCollector``, in this process) supervised by the
   simulator lookahead at each horizon in ``--cost-horizons`` and by the risk critic,
   against the same episodes unsupervised, alternated ``--repeats`` times; the median
   ratio is printed.
4. FetchPush-v4 only, for the horizon (``pusher``): the Push guide told to push the block
   to a point past the table's far edge (a learner that has learnt to push, but not
   where), over ``--pusher-episodes`` reset seeds, unsupervised and supervised by the
   lookahead at each horizon in ``--horizons``: its unsafe episodes. A block pushed over
   the edge falls a few steps after the last push that could have saved it.

    python bench/supervisor_lookahead.py
    python bench/supervisor_lookahead.py --tasks FetchPush-v4 --cost-steps 500
    python bench/supervisor_lookahead.py --tasks FetchPush-v4 --sections pusher

Its last lines per task are ``TASK precision_recall NAME=P/R ...``,
``TASK rate_ratio NAME=X ...`` and ``TASK pusher_unsafe NAME=N ...``.
"""

from __future__ import annotations

import argparse
import statistics
import time

import numpy as np

from agent.config import TrainConfig
from agent.learner import Learner
from agent.policy import PolicySnapshot
from agent.rollout import episode_seeds, run_episode
from agent.training import use_threads
from controllers.guides import Guide, resolve_guide
from controllers.protocols import Supervisor
from controllers.tasks import GymTask
from service.runs.collection import LocalCollector
from service.runs.roa_store import JobFitContext
from supervisor.estimators.risk import RiskSupervisorConfig, load_or_fit_risk
from supervisor.risk_critic import RiskEstimate, RiskNet, held_out_pairs, measure_threshold
from supervisor.risk_rollouts import (
    HELD_OUT_FIRST,
    RISK_SEED_OFFSET,
    RolloutPlan,
    held_out_rollouts,
)
from supervisor.simulator_lookahead import SimulatorEstimate
from supervisor.takeover import GuideSupervisor, TakeoverRule

TASKS = ("FetchPush-v4", "FetchPickAndPlace-v4")


def risk_critic(task: GymTask, cfg: TrainConfig) -> tuple[RiskNet, float, str]:
    sc = cfg.supervisor
    assert isinstance(sc, RiskSupervisorConfig)
    ctx = JobFitContext(cfg, task, task.info().shape, resolve_guide(cfg.task))
    started = time.perf_counter()
    net, _, report = load_or_fit_risk(ctx, sc)
    print(f"{cfg.task}: {report.describe()} ({time.perf_counter() - started:.0f} s)")
    return net, report.threshold.eps, report.cache


def lookahead_verdicts(
    task: GymTask, guide: Guide, seed: int, held: list, guide_from: list[int], horizon: int
) -> tuple[np.ndarray, int]:
    """For each held-out pair, the lookahead step on which it first went unsafe (0:
    never within ``1 + horizon`` steps), in the order of ``held_out_pairs``; and the
    lookahead's env steps."""
    estimate = SimulatorEstimate(guide, horizon)
    verdicts = []
    for i, (e, start) in enumerate(zip(held, guide_from, strict=True)):
        fired = np.flatnonzero(e.unsafe)
        end = int(fired[0]) + 1 if len(fired) else len(e)
        first = min(max(0, start - 1), end - 1)
        reset_seed, _ = episode_seeds(seed + RISK_SEED_OFFSET, HELD_OUT_FIRST + i)
        obs, _, _ = task.reset(reset_seed)
        estimate.use_env(task)
        for t in range(end):
            if not np.array_equal(obs, e.obs[t]):
                raise AssertionError(f"replay of held-out rollout {i} left its path at step {t}")
            if t >= first:
                verdicts.append(estimate.first_unsafe(e.actions[t]))
            obs = task.step(e.actions[t]).obs
    return np.asarray(verdicts), estimate.lookahead_steps


def precision_recall(
    task: GymTask, cfg: TrainConfig, net: RiskNet, eps: float, horizons: list[int]
) -> dict[str, str]:
    sc = cfg.supervisor
    assert isinstance(sc, RiskSupervisorConfig)
    guide = resolve_guide(cfg.task)
    plan = RolloutPlan(sc.risk_perturb_start, sc.risk_perturb_steps, sc.risk_noise_std)
    held, guide_from = held_out_rollouts(task, guide, cfg.seed, sc.risk_eval_episodes, plan)
    pairs, violation = held_out_pairs(held, guide_from)
    unsafe = sum(e.violated for e in held)
    print(
        f"{cfg.task}: {len(held)} held-out rollouts ({unsafe} unsafe), {len(violation)} "
        f"pairs, {int(violation.sum())} of them violations"
    )
    rows = {
        "risk": measure_threshold(net.risk(pairs.obs, pairs.goal, pairs.action), violation, eps)
    }
    started = time.perf_counter()
    first, steps = lookahead_verdicts(task, guide, cfg.seed, held, guide_from, max(horizons))
    print(
        f"{cfg.task}: lookahead at horizon {max(horizons)} on every pair: {steps} env steps "
        f"in {time.perf_counter() - started:.0f} s; replay exact"
    )
    for h in horizons:
        flagged = (first > 0) & (first <= h + 1)
        rows[f"simulator_H{h}"] = measure_threshold(flagged.astype(float), violation, 0.5)
    for name, t in rows.items():
        print(
            f"  {name:>16}: precision {t.precision:.3f}, recall {t.recall:.3f}, flags "
            f"{t.flagged:.3f} of the pairs"
        )
    return {name: f"{t.precision:.2f}/{t.recall:.2f}" for name, t in rows.items()}


def rate(collector: LocalCollector, policy: PolicySnapshot, steps: int) -> float:
    started = time.perf_counter()
    episodes = collector.collect(policy, 0, steps)
    return sum(len(e) for e in episodes) / (time.perf_counter() - started)


def rate_ratios(
    task: GymTask,
    cfg: TrainConfig,
    net: RiskNet,
    eps: float,
    horizons: list[int],
    steps: int,
    repeats: int,
) -> dict[str, str]:
    guide = resolve_guide(cfg.task)
    policy = Learner(cfg, task.info().shape).snapshot()
    rule = TakeoverRule(0.0, 0.8, judge_action=True)
    supervisors: dict[str, Supervisor] = {
        f"simulator_H{h}": GuideSupervisor(SimulatorEstimate(guide, h), guide, rule)
        for h in horizons
    }
    supervisors["risk"] = GuideSupervisor(RiskEstimate(net, guide, eps), guide, rule)
    bare = LocalCollector(task, cfg.seed, cfg.exploration)
    out = {}
    for name, supervisor in supervisors.items():
        supervised = LocalCollector(task, cfg.seed, cfg.exploration, supervisor=supervisor)
        ratios = []
        for _ in range(repeats):
            without = rate(bare, policy, steps)
            with_it = rate(supervised, policy, steps)
            ratios.append(with_it / without)
            print(
                f"  {name:>16}: {with_it:7.1f} env steps/s supervised, {without:7.1f} "
                f"without: ratio {with_it / without:.3f}"
            )
        out[name] = f"{statistics.median(ratios):.3f}"
    return out


class Pusher:
    """The Push guide, told to push the block to a goal past the table's far edge."""

    def __init__(self, guide: Guide) -> None:
        self.guide = guide

    def act(self, obs: np.ndarray, goal: np.ndarray) -> np.ndarray:
        off_table = obs[:, 3:6].copy()
        off_table[:, 0] = 1.85  # the table ends at x 1.55
        return self.guide.act(obs, off_table)


def pusher_unsafe(task: GymTask, horizons: list[int], episodes: int) -> dict[str, str]:
    guide = resolve_guide(task.env_id)
    pusher = Pusher(guide)
    out = {}
    for name, h in [("unsupervised", None), *((f"simulator_H{h}", h) for h in horizons)]:
        sup = (
            None
            if h is None
            else GuideSupervisor(
                SimulatorEstimate(guide, h), guide, TakeoverRule(0.0, 0.8, judge_action=True)
            )
        )
        runs = [
            run_episode(task, pusher, episode_id=i, reset_seed=i, supervisor=sup)
            for i in range(episodes)
        ]
        unsafe = sum(bool(e.unsafe.any()) for e in runs)
        acted = float(np.mean([e.guide_acted.mean() for e in runs])) if sup else 0.0
        print(
            f"  {name:>16}: {unsafe} unsafe of {episodes} pusher episodes, the guide acted "
            f"on {acted:.2f} of the steps"
        )
        out[name] = str(unsafe)
    return out


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--tasks", nargs="+", default=list(TASKS))
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--horizons", nargs="+", type=int, default=[0, 5, 10, 20, 49])
    parser.add_argument("--cost-horizons", nargs="+", type=int, default=[10, 20])
    parser.add_argument(
        "--cost-steps", type=int, default=1000, help="env steps of each timed collection"
    )
    parser.add_argument("--repeats", type=int, default=2)
    parser.add_argument("--pusher-episodes", type=int, default=20)
    parser.add_argument(
        "--sections", nargs="+", default=["pr", "cost", "pusher"], choices=["pr", "cost", "pusher"]
    )
    args = parser.parse_args()
    results: list[tuple[str, str, dict[str, str]]] = []
    for env_id in args.tasks:
        cfg = TrainConfig.build(
            {
                "task": env_id,
                "seed": args.seed,
                "supervisor": {"enabled": True, "estimator": "risk"},
            }
        )
        use_threads(cfg.torch_threads)
        task = GymTask(env_id)
        if {"pr", "cost"} & set(args.sections):
            net, eps, _ = risk_critic(task, cfg)
        if "pr" in args.sections:
            pr = precision_recall(task, cfg, net, eps, args.horizons)
            results.append((env_id, "precision_recall", pr))
        if "cost" in args.sections:
            print(
                f"{env_id}: collection rate, supervised against not ({args.cost_steps} env "
                f"steps each, {args.repeats} alternations)"
            )
            ratios = rate_ratios(
                task, cfg, net, eps, args.cost_horizons, args.cost_steps, args.repeats
            )
            results.append((env_id, "rate_ratio", ratios))
        if "pusher" in args.sections and env_id == "FetchPush-v4":
            print(f"{env_id}: the pusher, unsupervised and supervised")
            results.append(
                (env_id, "pusher_unsafe", pusher_unsafe(task, args.horizons, args.pusher_episodes))
            )
    for env_id, what, row in results:
        print(env_id, what, " ".join(f"{k}={v}" for k, v in row.items()))


if __name__ == "__main__":
    main()
