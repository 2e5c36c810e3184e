"""The supervisor's cost: the collection rate with the risk supervisor against without.

One process at one thread (torch's and the BLAS libraries'), FetchPush-v4. The risk
critic is the run's own kind of estimate (``supervisor.estimator=risk``, fitted as
``shepherd train --supervisor on`` fits it, or read from ``$SHEPHERD_CACHE/roa`` when
fitted before; the fit is outside the clock). Both sides collect the same training
episodes (the same episode ids, so the same reset seeds and exploration noise) with the
same untrained actor, through the collector training uses (``LocalCollector.collect``),
and are timed by ``time.perf_counter`` around that call alone: env steps over wall clock,
over the same span. The two alternate, ``--repeats`` times each, so a change of load on
the machine falls on both.

    python bench/supervisor_cost.py                   # 5000 env steps, 3 repeats
    python bench/supervisor_cost.py --steps 2000 --repeats 5 \
        --set supervisor.risk_collect_steps=2000      # a smaller fit

It prints each repeat's rates and ratio, the takeover fraction (the share of steps the
guide acted, which costs its own action and a second judgement), and last, exactly
``supervisor_cost_ratio=X``: the median over the repeats of the supervised rate over the
unsupervised one (1: free).
"""

from __future__ import annotations

import os

for _var in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ[_var] = "1"  # before numpy loads its BLAS: one thread, as a worker runs

import argparse  # noqa: E402
import dataclasses  # noqa: E402
import statistics  # noqa: E402
import time  # noqa: E402
from dataclasses import dataclass  # noqa: E402

import torch  # noqa: E402

from agent.config import TrainConfig  # noqa: E402
from agent.learner import Learner  # noqa: E402
from agent.policy import PolicySnapshot  # noqa: E402
from agent.progress import no_progress  # noqa: E402
from clients.cli.spec import parse_sets  # noqa: E402
from controllers.protocols import Supervisor  # noqa: E402
from controllers.tasks import GymTask  # noqa: E402
from service.runs.collection import LocalCollector  # noqa: E402
from service.runs.compose import supervisor_for  # noqa: E402

TASK = "FetchPush-v4"


@dataclass
class Timed:
    """One side's collection, summed over the chunks of a span."""

    steps: int = 0
    seconds: float = 0.0
    cpu_seconds: float = 0.0
    guide_steps: int = 0

    @property
    def rate(self) -> float:
        return self.steps / self.seconds

    @property
    def cpu_rate(self) -> float:
        return self.steps / self.cpu_seconds

    def add(
        self, collector: LocalCollector, policy: PolicySnapshot, first: int, steps: int
    ) -> None:
        wall, cpu = time.perf_counter(), time.process_time()
        episodes = collector.collect(policy, first, steps)
        self.seconds += time.perf_counter() - wall
        self.cpu_seconds += time.process_time() - cpu
        self.steps += sum(len(e) for e in episodes)
        self.guide_steps += sum(int(e.guide_acted.sum()) for e in episodes)


def span(
    cfg: TrainConfig,
    task: GymTask,
    policy: PolicySnapshot,
    supervisor: Supervisor,
    steps: int,
    chunk: int,
) -> tuple[Timed, Timed]:
    """Both sides over the same ``steps`` env steps, alternating every ``chunk`` of them
    (the same episodes on both sides; which side goes first alternates too)."""
    off, on = Timed(), Timed()
    bare = LocalCollector(task, cfg.seed, cfg.exploration, 1)
    guarded = LocalCollector(task, cfg.seed, cfg.exploration, 1, supervisor)
    episode_len = task.info().max_episode_steps or 50
    for i, first in enumerate(range(0, steps, chunk)):
        first_episode = first // episode_len
        sides = [(off, bare), (on, guarded)]
        for timed, collector in sides if i % 2 == 0 else sides[::-1]:
            timed.add(collector, policy, first_episode, chunk)
    return off, on


def drifting(policy: PolicySnapshot, drift: float) -> PolicySnapshot:
    """The actor with ``drift`` added to its first action's pre-activation bias: it drives
    the gripper steadily along x, as an untrained actor often does, so the guide acts."""
    weights = list(policy.weights)
    bias = weights[-1].copy()
    bias[0] += drift
    weights[-1] = bias
    return dataclasses.replace(policy, weights=tuple(weights))


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--steps", type=int, default=5000, help="env steps per timed span")
    parser.add_argument("--repeats", type=int, default=3, help="alternating pairs of spans")
    parser.add_argument(
        "--chunk", type=int, default=500, help="env steps per side before the other's turn"
    )
    parser.add_argument(
        "--drift", type=float, default=0.0, help="bias the actor along x (the guide then acts)"
    )
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument(
        "--set", action="append", default=[], metavar="KEY=VALUE", help="a run setting"
    )
    args = parser.parse_args()
    torch.set_num_threads(1)
    cfg = TrainConfig.build(
        {"task": TASK, "method": "none", "seed": args.seed, "torch_threads": 1}
    ).with_overrides(
        {"supervisor.enabled": True, "supervisor.estimator": "risk", **parse_sets(args.set)}
    )
    task = GymTask(TASK)
    shape = task.info().shape
    fit_started = time.perf_counter()
    supervisor = supervisor_for(None, cfg, task, shape, no_progress).supervisor
    print(f"risk supervisor ready in {time.perf_counter() - fit_started:.1f} s")
    policy = Learner(cfg, shape).snapshot()  # untrained: what an early round collects with
    if args.drift:
        policy = drifting(policy, args.drift)
    span(cfg, task, policy, supervisor, 2 * args.chunk, args.chunk)  # warm-up, unclocked
    ratios, cpu_ratios = [], []
    for i in range(args.repeats):
        off, on = span(cfg, task, policy, supervisor, args.steps, args.chunk)
        ratios.append(on.rate / off.rate)
        cpu_ratios.append(on.cpu_rate / off.cpu_rate)
        print(
            f"repeat {i + 1}: without {off.rate:.0f} env steps/s, with {on.rate:.0f} (guide "
            f"acted on {on.guide_steps / on.steps:.2f} of the steps): ratio {ratios[-1]:.3f}; "
            f"by CPU time {off.cpu_rate:.0f} and {on.cpu_rate:.0f}, {cpu_ratios[-1]:.3f}"
        )
    print(
        f"wall-clock ratios {', '.join(f'{r:.3f}' for r in ratios)}; by CPU time "
        f"{', '.join(f'{r:.3f}' for r in cpu_ratios)} (median "
        f"{statistics.median(cpu_ratios):.3f}); load average "
        f"{', '.join(f'{x:.1f}' for x in os.getloadavg())}"
    )
    print(f"supervisor_cost_ratio={statistics.median(ratios):.3f}")


if __name__ == "__main__":
    main()
