"""Learning check against the peer: SB3 TD3 + HER on Shepherd's fixed test set.

    python bench/learning_sb3.py --task FetchPush-v4 --steps 200000 --seed 0 -o runs/sb3-push.jsonl

Trains SB3 at Shepherd's default settings (``sb3_peer.make_sb3_td3``; SB3 has no random-
action exploration or observation normalisation, so those two differ) and evaluates
every ``--eval-every`` env steps on the same 100 (initial state, goal) pairs that
``shepherd train`` uses, printing and writing one JSON row per evaluation.
"""

from __future__ import annotations

import argparse
import json
import time

import numpy as np
import torch
from sb3_peer import make_sb3_td3

from controllers.tasks import fixed_test_seeds, make_env


def evaluate(model, task: str, size: int = 100) -> float:
    env = make_env(task)
    successes = []
    for seed in fixed_test_seeds(size):
        obs, _ = env.reset(seed=seed)
        info: dict = {}
        done = False
        while not done:
            action, _ = model.predict(obs, deterministic=True)
            obs, _, terminated, truncated, info = env.step(action)
            done = terminated or truncated
        successes.append(float(info.get("is_success", np.nan)))
    return float(np.mean(successes))


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--task", default="FetchPush-v4")
    parser.add_argument("--steps", type=int, default=200_000)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--eval-every", type=int, default=20_000)
    parser.add_argument("--threads", type=int, default=1)
    parser.add_argument("-o", "--output", default="sb3-learning.jsonl")
    args = parser.parse_args()
    torch.set_num_threads(args.threads)
    model = make_sb3_td3(args.task, args.seed)
    started = time.perf_counter()
    done = 0
    with open(args.output, "w") as out:
        while done < args.steps:
            chunk = min(args.eval_every, args.steps - done)
            model.learn(total_timesteps=chunk, reset_num_timesteps=False)
            done += chunk
            row = {
                "env_steps": done,
                "success_rate": evaluate(model, args.task),
                "wall_time": round(time.perf_counter() - started, 1),
            }
            print(json.dumps(row), flush=True)
            out.write(json.dumps(row) + "\n")


if __name__ == "__main__":
    main()
