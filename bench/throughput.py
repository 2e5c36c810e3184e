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


def run_shepherd(steps: int, seed: int, threads: int, overlap: bool) -> dict:
    """Shepherd's own training loop, as ``shepherd train`` runs it; evaluation excluded."""
    import tempfile
    from pathlib import Path

    from agent.config import TrainConfig
    from service.jobs.compose import start_run

    cfg = TrainConfig.build({
        "task": TASK, "seed": seed, "steps": steps, "torch_threads": threads,
        "schedule": {"overlap": overlap, "test_set_size": 1, "eval_every": 10**9,
                     "checkpoint_every": 10**9},
    })  # fmt: skip
    with tempfile.TemporaryDirectory() as tmp:
        trainer, _ = start_run(Path(tmp) / "run", cfg)
        try:
            trainer.train()
        finally:
            trainer.close()
        rows = [r for r in trainer.run.read_metrics() if r["kind"] == "train"]
    # Round rows time collection and training, not the evaluation or the checkpoint.
    seconds = sum(_round_steps(rows, i) / r["steps_per_second"] for i, r in enumerate(rows))
    grad = sum(r["gradient_steps"] for r in rows) / sum(r["train_seconds"] for r in rows)
    return {"env_steps": rows[-1]["env_steps"], "seconds": seconds, "grad_steps_per_s": grad}


def _round_steps(rows: list[dict], i: int) -> int:
    return rows[i]["env_steps"] - (rows[i - 1]["env_steps"] if i else 0)


def run_sb3(steps: int, seed: int, threads: int) -> dict:
    import torch
    from sb3_peer import make_sb3_td3

    torch.set_num_threads(threads)
    model = make_sb3_td3(TASK, seed)
    started = time.perf_counter()
    model.learn(total_timesteps=steps)
    return {"env_steps": steps, "seconds": time.perf_counter() - started}


VARIANTS = {
    "sb3": lambda steps, seed, threads: run_sb3(steps, seed, threads),
    "shepherd": lambda steps, seed, threads: run_shepherd(steps, seed, threads, overlap=False),
    "shepherd-overlap": lambda steps, seed, threads: run_shepherd(steps, seed, threads, True),
}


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
    parser.add_argument("--variants", type=str, default=",".join(VARIANTS))
    parser.add_argument("--child", choices=list(VARIANTS))
    args = parser.parse_args()
    seeds = [int(s) for s in args.seeds.split(",")]
    threads = [int(t) for t in args.threads.split(",")]
    if args.child:
        result = VARIANTS[args.child](args.steps, seeds[0], threads[0])
        print("RESULT " + json.dumps(result))
        return

    flops = td3_step_flops(25, 3, 4)
    rates: dict[tuple[str, int], float] = {}
    print(f"{TASK}, {args.steps} env steps, seeds {seeds}, paper schedule (1000 x batch 100 "
          f"per 1000 env steps), 400-300; one TD3 step = {flops / 1e9:.3f} GFLOP")  # fmt: skip
    for n in threads:
        for which in args.variants.split(","):
            results = [measure(which, args.steps, s, n) for s in seeds]
            rate = statistics.median(r["env_steps"] / r["seconds"] for r in results)
            rates[(which, n)] = rate
            line = f"{which:16s} threads={n}  env_steps/s={rate:7.1f}"
            if "grad_steps_per_s" in results[0]:
                g = statistics.median(r["grad_steps_per_s"] for r in results)
                frac = g * flops / 1e9 / (PEAK_GFLOPS_PER_CORE * n)
                line += f"  grad_steps/s={g:6.1f}  {g * flops / 1e9:5.1f} GFLOP/s"
                line += f" = {frac:.0%} of {n}-core fp32 peak"
            if ("sb3", n) in rates and which != "sb3":
                line += f"  ratio_vs_sb3_same_threads={rate / rates[('sb3', n)]:.2f}"
            print(line, flush=True)
    best_sb3 = max((v for (w, _), v in rates.items() if w == "sb3"), default=float("nan"))
    for which in args.variants.split(","):
        if which != "sb3":
            best = max(v for (w, _), v in rates.items() if w == which)
            print(f"{which}: best {best:.1f} env steps/s = {best / best_sb3:.2f} x SB3's best")
    best_shepherd = max(v for (w, _), v in rates.items() if w != "sb3")
    print(f"ratio_vs_sb3={best_shepherd / best_sb3:.2f}")


if __name__ == "__main__":
    main()
