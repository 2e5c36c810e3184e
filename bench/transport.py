"""Collection through Zenoh workers against the same episode loop in-process.

The same policy (a 400-300 actor with random weights) collects the same training
episodes (seeded by run seed and episode id) three ways: ``LocalCollector`` in this
process, one worker process over Zenoh on loopback, and two. Each collector first runs
one round to warm up (environment construction, the policy's first transfer), then
``--rounds`` timed rounds of ``--steps`` env steps. Printed: env steps per second of
each, and the ratios

- ``transport_ratio``: 1 worker over in-process (the overhead of the transport);
- ``scaling_ratio``: 2 workers over 1 (bounded by the free cores of this machine).

Both rates depend on what else runs on the cores; the per-episode cost of the protocol
(encoding, MAC and decoding of one episode's frame), printed beside the episode loop's
own time per episode, does not.

With ``--training N``, also N env steps of training at the paper's schedule (400-300
networks, 1000 gradient steps per 1000 env steps, one torch thread), synchronous and
in-process against ``--overlap`` on one worker, timed by the rounds' own clocks (no
evaluation or checkpoint, the first round left out): ``overlap_ratio``.

    python bench/transport.py                       # FetchPush-v4, 2 rounds of 1000 steps
    python bench/transport.py --steps 2000 --rounds 3 --task FetchReach-v4
    python bench/transport.py --training 3000
"""

from __future__ import annotations

import argparse
import itertools
import os
import statistics
import sys
import time
from pathlib import Path

import numpy as np

from agent.config import ExplorationConfig
from agent.policy import PolicySnapshot
from controllers.tasks import GymTask
from service.runs.collection import LocalCollector
from service.transport.checks import EpisodeDims
from service.transport.collector import WorkerOptions, ZenohCollector


def random_policy(obs_dim: int, goal_dim: int, act_dim: int, hidden=(400, 300)) -> PolicySnapshot:
    rng = np.random.default_rng(0)
    sizes = (obs_dim + goal_dim, *hidden, act_dim)
    weights: list[np.ndarray] = []
    for a, b in itertools.pairwise(sizes):
        weights += [
            (rng.standard_normal((a, b)) / np.sqrt(a)).astype(np.float32),
            np.zeros(b, np.float32),
        ]
    return PolicySnapshot(
        version=0,
        weights=tuple(weights),
        obs_mean=np.zeros(obs_dim, np.float32),
        obs_std=np.ones(obs_dim, np.float32),
        goal_mean=np.zeros(goal_dim, np.float32),
        goal_std=np.ones(goal_dim, np.float32),
        clip=5.0,
    )


def rate(collector, policy: PolicySnapshot, steps: int, rounds: int) -> float:
    """Median env steps per second over ``rounds`` rounds, after one warm-up round."""
    first = 0
    collector.collect(policy, first, steps)
    rates = []
    for _ in range(rounds):
        first += 10_000  # fresh episode ids each round
        started = time.perf_counter()
        episodes = collector.collect(policy, first, steps)
        rates.append(sum(len(e) for e in episodes) / (time.perf_counter() - started))
    return statistics.median(rates)


def training_rate(task: str, steps: int, workers: WorkerOptions | None, overlap: bool) -> float:
    """Env steps per second of a training run, over its rounds (collection and training)."""
    import tempfile

    from agent.config import TrainConfig
    from service.runs.compose import start_run

    cfg = TrainConfig.build(
        {
            "task": task,
            "steps": steps,
            "torch_threads": 1,
            "schedule": {
                "overlap": overlap,
                "test_set_size": 1,
                "eval_every": 10**9,
                "checkpoint_every": 10**9,
            },
        }
    )
    with tempfile.TemporaryDirectory() as tmp:
        trainer, _ = start_run(Path(tmp) / "run", cfg, workers=workers)
        try:
            trainer.train()
        finally:
            trainer.close()
        rows = [r for r in trainer.run.read_metrics() if r["kind"] == "train"]
    # The first round is left out: it builds the workers' environments.
    seconds, steps = 0.0, 0
    for before, row in itertools.pairwise(rows):
        seconds += (row["env_steps"] - before["env_steps"]) / row["steps_per_second"]
        steps += row["env_steps"] - before["env_steps"]
    return steps / seconds


def frame_cost(task: GymTask, policy: PolicySnapshot, repeats: int = 200) -> tuple[float, float]:
    """Seconds per episode of the protocol (encode + decode) and of the episode loop."""
    from agent.rollout import episode_seeds, run_episode
    from service.transport.messages import EpisodeResult
    from service.transport.wire import decode, encode

    reset_seed, rng = episode_seeds(0, 0)
    started = time.perf_counter()
    episode = run_episode(
        task, policy, episode_id=0, reset_seed=reset_seed, exploration=ExplorationConfig(), rng=rng
    )
    loop_s = time.perf_counter() - started
    secret, key = b"k" * 32, "shepherd/bench/from/w"
    started = time.perf_counter()
    for _ in range(repeats):
        decode(key, secret, "bench", encode(key, secret, "bench", EpisodeResult("w", 0, episode)))
    return (time.perf_counter() - started) / repeats, loop_s


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--task", default="FetchPush-v4")
    parser.add_argument("--steps", type=int, default=1000, help="env steps per round")
    parser.add_argument("--rounds", type=int, default=2, help="timed rounds per collector")
    parser.add_argument(
        "--training", type=int, default=0, metavar="N", help="also time N env steps of training"
    )
    args = parser.parse_args()

    task = GymTask(args.task)
    shape = task.info().shape
    policy = random_policy(shape.obs_dim, shape.goal_dim, shape.act_dim)
    dims = EpisodeDims(shape.obs_dim, shape.goal_dim, shape.act_dim)
    exploration = ExplorationConfig()

    rates = {
        "in-process": rate(LocalCollector(task, 0, exploration), policy, args.steps, args.rounds)
    }
    for n in (1, 2):
        z = ZenohCollector(args.task, 0, exploration, dims, WorkerOptions(local=n), test_set_size=1)
        try:
            rates[f"{n} worker{'s' if n > 1 else ''}"] = rate(z, policy, args.steps, args.rounds)
        finally:
            z.close()
    cores, load = len(os.sched_getaffinity(0)), os.getloadavg()[0]
    print(
        f"{args.task}, {args.rounds} rounds of {args.steps} env steps, {cores} cores, "
        f"load average {load:.1f} (other processes share these cores)"
    )
    for name, value in rates.items():
        print(f"  {name:>10}: {value:7.1f} env steps/s")
    codec_s, loop_s = frame_cost(task, policy)
    print(
        f"  protocol: {codec_s * 1e6:.0f} us per episode (encode + decode), against "
        f"{loop_s * 1e3:.0f} ms for the episode loop ({codec_s / loop_s:.2%})"
    )
    print(f"transport_ratio={rates['1 worker'] / rates['in-process']:.3f}")
    print(f"scaling_ratio={rates['2 workers'] / rates['1 worker']:.3f}")
    if args.training:
        sync = training_rate(args.task, args.training, None, overlap=False)
        overlapped = training_rate(args.task, args.training, WorkerOptions(local=1), overlap=True)
        print(f"  training, synchronous in-process: {sync:6.1f} env steps/s")
        print(f"  training, overlapped on 1 worker: {overlapped:6.1f} env steps/s")
        print(f"overlap_ratio={overlapped / sync:.3f}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
