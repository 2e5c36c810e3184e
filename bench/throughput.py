"""Training throughput: Shepherd against stable-baselines3 TD3 + HerReplayBuffer.

Both train FetchPush-v4 at the paper's schedule (1000 gradient steps of batch 100 after
every 1000 env steps, 400-300 networks, the same TD3 and HER settings), side by side in
one run. Each configuration runs in its own process, so thread settings do not leak.
Printed: env steps per second including training for each, their ratios, and the
gradient step's FLOP rate as a fraction of this CPU's fp32 peak.

    python bench/throughput.py                      # 8000 steps, 3 seeds, 1 and 2 threads
    python bench/throughput.py --steps 3000 --seeds 1

The last line is ``ratio_vs_sb3=X``: Shepherd's best rate over stock SB3's best.
"""

from __future__ import annotations

import argparse
import itertools
import json
import statistics
import subprocess
import sys
import time

TASK = "FetchPush-v4"
PEAK_GFLOPS_PER_CORE = 170.0
"""fp32 peak of one core of the reference machine (AVX-512 FMA); see the learner issue."""


def td3_step_flops(obs_dim: int, goal_dim: int, act_dim: int, hidden=(400, 300), batch=100):
    """Matmul FLOPs of one TD3 update (critic step every time, actor step every other)."""

    def mlp(sizes):
        return 2 * batch * sum(a * b for a, b in itertools.pairwise(sizes))

    actor = mlp((obs_dim + goal_dim, *hidden, act_dim))
    critic = mlp((obs_dim + goal_dim + act_dim, *hidden, 1))
    critic_step = actor + 2 * critic + 3 * 2 * critic  # target actor, target twins, twins fwd+bwd
    actor_step = 3 * actor + 2 * critic  # actor fwd+bwd, Q1 fwd + input grad
    return critic_step + actor_step / 2


def run_shepherd(steps: int, seed: int, threads: int) -> dict:
    import torch

    from agent.config import TrainConfig
    from agent.learner import Learner
    from controllers.tasks import GymTask
    from service.collection import LocalCollector

    torch.set_num_threads(threads)
    cfg = TrainConfig.build({"task": TASK, "seed": seed, "steps": steps})
    task = GymTask(TASK)
    learner = Learner(cfg, task.info().shape)
    collector = LocalCollector(task, seed, cfg.exploration)
    env_steps = episodes = 0
    train_time = 0.0
    started = time.perf_counter()
    while env_steps < steps:
        batch = collector.collect(learner.snapshot(), episodes, cfg.schedule.train_every)
        learner.add_episodes(batch)
        env_steps += sum(len(e) for e in batch)
        episodes += len(batch)
        t = time.perf_counter()
        learner.train(cfg.schedule.gradient_steps)
        train_time += time.perf_counter() - t
    total = time.perf_counter() - started
    grad_steps = cfg.schedule.gradient_steps * (env_steps // cfg.schedule.train_every)
    return {"env_steps": env_steps, "seconds": total, "grad_steps_per_s": grad_steps / train_time}


def run_sb3(steps: int, seed: int, threads: int) -> dict:
    import gymnasium as gym
    import numpy as np
    import torch
    from stable_baselines3 import TD3, HerReplayBuffer
    from stable_baselines3.common.noise import NormalActionNoise

    from controllers.tasks import make_env

    torch.set_num_threads(threads)
    env = make_env(TASK)
    assert isinstance(env.action_space, gym.spaces.Box)
    act_dim = env.action_space.shape[0]
    model = TD3(
        "MultiInputPolicy",
        env,
        learning_rate=1e-3,
        buffer_size=1_000_000,
        # SB3 trains once num_timesteps > learning_starts: 999 makes it train after the
        # first 1000 steps, as Shepherd does, so both run the same number of updates.
        learning_starts=999,
        batch_size=100,
        tau=0.005,
        gamma=0.98,
        train_freq=(1000, "step"),
        gradient_steps=1000,
        action_noise=NormalActionNoise(np.zeros(act_dim), 0.2 * np.ones(act_dim)),
        replay_buffer_class=HerReplayBuffer,
        replay_buffer_kwargs={"n_sampled_goal": 4, "goal_selection_strategy": "future"},
        policy_delay=2,
        target_policy_noise=0.2,
        target_noise_clip=0.5,
        policy_kwargs={"net_arch": [400, 300]},
        seed=seed,
        device="cpu",
        verbose=0,
    )
    started = time.perf_counter()
    model.learn(total_timesteps=steps)
    return {"env_steps": steps, "seconds": time.perf_counter() - started}


def child(which: str, steps: int, seed: int, threads: int) -> None:
    result = (run_shepherd if which == "shepherd" else run_sb3)(steps, seed, threads)
    print("RESULT " + json.dumps(result))


def measure(which: str, steps: int, seed: int, threads: int) -> dict:
    cmd = [sys.executable, __file__, "--child", which, "--steps", str(steps),
           "--seeds", str(seed), "--threads", str(threads)]  # fmt: skip
    out = subprocess.run(cmd, capture_output=True, text=True, check=False)
    lines = [x for x in out.stdout.splitlines() if x.startswith("RESULT ")]
    if out.returncode != 0 or not lines:
        raise SystemExit(f"{which} failed:\n{out.stderr[-2000:]}")
    return json.loads(lines[-1].removeprefix("RESULT "))


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--steps", type=int, default=8000)
    parser.add_argument("--seeds", type=str, default="0,1,2")
    parser.add_argument("--threads", type=str, default="1,2")
    parser.add_argument("--child", choices=["shepherd", "sb3"])
    args = parser.parse_args()
    seeds = [int(s) for s in args.seeds.split(",")]
    threads = [int(t) for t in args.threads.split(",")]
    if args.child:
        child(args.child, args.steps, seeds[0], threads[0])
        return

    flops = td3_step_flops(25, 3, 4)
    rates: dict[tuple[str, int], float] = {}
    print(f"{TASK}, {args.steps} env steps, seeds {seeds}, paper schedule (1000 x batch 100 "
          f"per 1000 env steps), 400-300; one TD3 step = {flops / 1e9:.3f} GFLOP")  # fmt: skip
    for n in threads:
        for which in ("sb3", "shepherd"):
            results = [measure(which, args.steps, s, n) for s in seeds]
            rate = statistics.median(r["env_steps"] / r["seconds"] for r in results)
            rates[(which, n)] = rate
            line = f"{which:9s} threads={n}  env_steps/s={rate:7.1f}"
            if which == "shepherd":
                g = statistics.median(r["grad_steps_per_s"] for r in results)
                frac = g * flops / 1e9 / (PEAK_GFLOPS_PER_CORE * n)
                line += f"  grad_steps/s={g:6.1f}  {g * flops / 1e9:5.1f} GFLOP/s"
                line += f" = {frac:.0%} of fp32 peak"
            print(line, flush=True)
        print(f"ratio at threads={n}: {rates[('shepherd', n)] / rates[('sb3', n)]:.2f}")
    best_sb3 = max(v for (w, _), v in rates.items() if w == "sb3")
    best_shepherd = max(v for (w, _), v in rates.items() if w == "shepherd")
    print(f"ratio_vs_sb3={best_shepherd / best_sb3:.2f}")


if __name__ == "__main__":
    main()
