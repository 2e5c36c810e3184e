"""Training throughput, measured fairly: Shepherd against stable-baselines3 at its best.

Every configuration trains FetchPush-v4 at the paper's schedule (1000 gradient steps of
batch 100 after every 1000 env steps, 400-300 networks, HER k = 4, the same TD3 settings),
each in its own process, at 1 torch thread:

- ``sb3``: stock stable-baselines3 TD3 + HerReplayBuffer;
- ``sb3_tuned``: the same with the two one-line switches Shepherd uses, flushed denormals
  (``torch.set_flush_denormal(True)``) and fused Adam
  (``policy_kwargs={"optimizer_kwargs": {"fused": True}}``);
- ``shepherd``: synchronous (the paper's schedule), one process;
- ``shepherd_compiled``: the same with ``td3_update=compiled`` (the update as one
  ``torch.compile`` graph; compiled when the learner is built, outside the clock);
- ``shepherd_qfilter``: the same with the paper's guidance (the guide's action for every
  sample of every batch, Q^G's forward pass), for the guidance overhead;
- ``shepherd_bf16`` (only when named in ``--configs``): ``shepherd_compiled`` with
  ``td3_precision=bf16`` (matrix products in bfloat16; off by default, see agent/README.md);
- ``shepherd_2threads`` and ``sb3_tuned_2threads`` (only when named): ``shepherd`` and
  ``sb3_tuned`` at 2 torch threads, both cores for each side's matrix products;
- ``shepherd_overlap``: ``--overlap``: a second process collects the next round on the other
  core, with the actor one round staler than the paper's schedule. It uses two cores and
  changes what is learned, so it is reported on its own line, never as the headline.

The clock: ``time.perf_counter`` around the training call alone (SB3's ``learn``,
Shepherd's ``Trainer.train``), in a run of ``--short`` and one of ``--long`` env steps;
the rate is ``(long - short) / (T_long - T_short)``, so set-up (building networks and
environments, fitting or loading Q^G) is outside the span and what every run does once at
its end (Shepherd's final evaluation and checkpoint) cancels. Both sides are timed the same
way over the same span.

The CPU's fp32 peak is measured here at run time (a 2048 x 2048 matmul at 1 thread, best
of several), and the gradient step's FLOP rate is Shepherd's ``TD3Networks.update`` timed
alone on batches from the long run's buffer, as a fraction of that peak.

    python bench/throughput.py                         # 2000 and 7000 steps, once each
    python bench/throughput.py --repeats 3             # median of three
    python bench/throughput.py --configs sb3,shepherd  # a subset (the ratios need theirs)

Its last lines are exactly ``sync_vs_sb3=X``, ``sync_vs_sb3_tuned=Y``, ``peak_fraction=Z``
and ``overlap_vs_sync=W`` (the overlapped env-step rate over the synchronous learner's
gradient-step rate: 1 means collection is fully hidden behind training). Above them:
``guidance_overhead=Z``, qfilter's training-round time over none's minus 1 (the median of
the long runs' per-round ``train_seconds``, the learner's own clock around a round's
sampling, guide actions, Q^G and updates; two processes, so it moves by the 5-10% that one
process's update speed differs from another's here), ``guidance_work=G`` (the guide's
actions and Q^G of a round, timed alone in qfilter's process, over its round time),
``guidance_overhead_in_process=I`` (qfilter's whole round, BC term included, over the same
learner's round without guidance, alternated in qfilter's process), and
``compiled_vs_sync=V``, ``peak_fraction_compiled=P``, ``compiled_vs_sb3=C`` and
``compiled_vs_sb3_tuned=T`` for the compiled update, and ``ceiling_vs_sb3=M`` and
``ceiling_vs_sb3_tuned=N``: the env-step rate with every gradient step at the measured
peak and collection costing MuJoCo's physics alone (timed here over 40 episodes), over
SB3's. The goals read ``default_vs_ceiling`` (the default's env-step rate over that
ceiling), ``default_vs_sb3_tuned`` (one core each) and, with the two-thread configs named,
``two_core_vs_sb3_tuned_two_threads`` and ``two_threads_vs_one``; ``compile_first_s`` and
``compile_cached_s`` are the compiled update's compile in a process with an empty inductor
cache and in the next process, which reads it. Needs
``pip install -e ".[bench]"`` (stable-baselines3).
"""

from __future__ import annotations

import argparse
import contextlib
import itertools
import json
import os
import shutil
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

from tqdm import tqdm

TASK = "FetchPush-v4"
CONFIGS = (
    "sb3",
    "sb3_tuned",
    "shepherd",
    "shepherd_compiled",
    "shepherd_qfilter",
    "shepherd_overlap",
)
OPTIONAL = ("shepherd_bf16", "shepherd_2threads", "sb3_tuned_2threads")
"""Configs run only when named in ``--configs``."""


def td3_step_flops(obs_dim: int, goal_dim: int, act_dim: int, hidden=(400, 300), batch=100):
    """Matmul FLOPs of one TD3 update (critic step every time, actor step every other)."""

    def mlp(sizes):
        return 2 * batch * sum(a * b for a, b in itertools.pairwise(sizes))

    actor = mlp((obs_dim + goal_dim, *hidden, act_dim))
    critic = mlp((obs_dim + goal_dim + act_dim, *hidden, 1))
    critic_step = actor + 2 * critic + 3 * 2 * critic  # target actor, target twins, twins fwd+bwd
    actor_step = 3 * actor + 2 * critic  # actor fwd+bwd, Q1 fwd + input grad
    return critic_step + actor_step / 2


def peak_gflops(n: int = 2048, repeats: int = 10) -> float:
    """This CPU's fp32 matmul rate at one thread, best of ``repeats``."""
    import torch

    torch.set_num_threads(1)
    a, b = torch.randn(n, n), torch.randn(n, n)
    torch.mm(a, b)  # warm-up
    best = float("inf")
    for _ in range(repeats):
        started = time.perf_counter()
        torch.mm(a, b)
        best = min(best, time.perf_counter() - started)
    return 2 * n**3 / best / 1e9


def physics_ms_per_step(episodes: int = 40) -> float:
    """MuJoCo's own time per env step of the task (its ``n_substeps`` calls of
    ``mj_step``) over ``episodes`` of the episode loop: no learner collects faster."""
    from fetch_step import PhysicsClock, collect
    from transport import random_policy

    from controllers.tasks import GymTask

    task = GymTask(TASK)
    try:
        shape = task.info().shape
        actor = random_policy(shape.obs_dim, shape.goal_dim, shape.act_dim)
        clock = PhysicsClock(task)
        steps, _ = collect(task, actor, range(episodes))
    finally:
        task.env.close()
    return 1000 * clock.seconds / steps


def run_sb3(steps: int, seed: int, tuned: bool, threads: int = 1) -> dict:
    import torch
    from sb3_peer import make_sb3_td3

    torch.set_num_threads(threads)
    if tuned:
        torch.set_flush_denormal(True)
    model = make_sb3_td3(TASK, seed, fused_adam=tuned)
    started = time.perf_counter()
    model.learn(total_timesteps=steps)
    return {"env_steps": steps, "seconds": time.perf_counter() - started}


def run_shepherd(
    steps: int,
    seed: int,
    method: str,
    overlap: bool,
    update: str = "eager",
    precision="fp32",
    threads: int = 1,
) -> dict:
    from agent.config import TrainConfig
    from service.runs.compose import start_run

    cfg = TrainConfig.build(
        {
            "task": TASK,
            "method": method,
            "seed": seed,
            "steps": steps,
            "torch_threads": threads,
            "td3_update": update,
            "td3_precision": precision,
            "schedule": {
                "overlap": overlap,
                "test_set_size": 1,
                "eval_every": 10**9,
                "checkpoint_every": 10**9,
            },
        }
    )
    with tempfile.TemporaryDirectory() as tmp:
        trainer, _ = start_run(Path(tmp) / "run", cfg)
        try:
            started = time.perf_counter()
            trainer.train()
            seconds = time.perf_counter() - started
            grad = gradient_step_rate(trainer.learner)
            rounds = [
                r["train_seconds"]
                for r in trainer.run.read_metrics()
                if r["kind"] == "train" and r["gradient_steps"] > 0
            ]
            guidance = guidance_seconds(trainer.learner)
            in_process = guided_round_ratio(trainer.learner, trainer.counters.env_steps)
            compiled = trainer.learner.td3.compiled
            compile_s = None if compiled is None else compiled.compile_seconds
        finally:
            trainer.close()
    result = {
        "env_steps": steps,
        "seconds": seconds,
        "grad_steps_per_s": grad,
        "train_round_s": statistics.median(rounds) if rounds else float("nan"),
    }
    if guidance is not None:
        result["guidance_round_s"] = guidance
    if in_process is not None:
        result["guided_round_ratio"] = in_process
    if compile_s is not None:
        result["compile_s"] = compile_s
    return result


@contextlib.contextmanager
def unguided(learner):
    """The learner without its guide and Q^G for the block: TD3 alone."""
    guide, guide_q = learner.guide, learner.guide_q
    learner.guide, learner.guide_q = None, None
    try:
        yield
    finally:
        learner.guide, learner.guide_q = guide, guide_q


def guided_round_ratio(learner, env_steps: int, steps: int = 1000, repeats: int = 3):
    """A whole training round of this learner with its guidance (the guide's actions, Q^G,
    the BC term in the actor's update) over the same learner's round without any (TD3
    alone), alternated ``repeats`` times in this process; the ratio of the medians. None
    without a guide. The round against round of ``guidance_overhead`` without the variance
    between two processes; it trains the learner on, after the timed run."""
    if learner.guide is None:
        return None
    guided, plain = [], []
    for _ in range(repeats):
        started = time.perf_counter()
        learner.train(steps, env_steps)
        guided.append(time.perf_counter() - started)
        with unguided(learner):  # no guide action: no BC term either
            started = time.perf_counter()
            learner.train(steps, env_steps)
            plain.append(time.perf_counter() - started)
    return statistics.median(guided) / statistics.median(plain)


def guidance_seconds(learner, steps: int = 1000, repeats: int = 5) -> float | None:
    """A round's guidance work alone, in this process: building the round's tensors with
    the guide's actions and Q^G's values (for the actor steps' minibatches, as a round
    does) less building them without; the median of ``repeats``. None without a guide.

    The round-against-round ``guidance_overhead`` compares two processes, and on this
    machine one process's updates run up to 10% faster than another's for no reason of
    the method's; this figure does not depend on that."""
    import numpy as np

    if learner.guide is None:
        return None
    rng = np.random.default_rng(0)
    actor_steps = np.arange(1, steps + 1) % learner.cfg.td3.policy_delay == 0
    spent = []
    for _ in range(repeats):
        batch = learner.buffer.sample(100, rng, n_batches=steps)
        started = time.perf_counter()
        learner.to_tensors(batch, actor_steps)
        guided = time.perf_counter() - started
        with unguided(learner):
            started = time.perf_counter()
            learner.to_tensors(batch, actor_steps)
            plain = time.perf_counter() - started
        spent.append(guided - plain)
    return statistics.median(spent)


def gradient_step_rate(learner, steps: int = 1000) -> float:
    """``TD3Networks.update_stacked`` alone (the updates of a round, as the learner runs
    them), on ``steps`` batches sampled from the run's buffer."""
    import numpy as np

    from agent.td3 import TensorBatch

    rng = np.random.default_rng(0)
    stacked = learner.to_tensors(learner.buffer.sample(100, rng, n_batches=steps))
    parts = (stacked.x, stacked.action, stacked.reward, stacked.next_x, stacked.terminated)
    started = time.perf_counter()
    learner.td3.update_stacked(TensorBatch(*parts))
    return steps / (time.perf_counter() - started)


RUNNERS = {
    "sb3": lambda steps, seed: run_sb3(steps, seed, tuned=False),
    "sb3_tuned": lambda steps, seed: run_sb3(steps, seed, tuned=True),
    "shepherd": lambda steps, seed: run_shepherd(steps, seed, "none", overlap=False),
    "shepherd_compiled": lambda steps, seed: run_shepherd(
        steps, seed, "none", overlap=False, update="compiled"
    ),
    "shepherd_qfilter": lambda steps, seed: run_shepherd(steps, seed, "qfilter", overlap=False),
    "shepherd_bf16": lambda steps, seed: run_shepherd(
        steps, seed, "none", overlap=False, update="compiled", precision="bf16"
    ),
    "shepherd_overlap": lambda steps, seed: run_shepherd(steps, seed, "none", overlap=True),
    "shepherd_2threads": lambda steps, seed: run_shepherd(
        steps, seed, "none", overlap=False, threads=2
    ),
    "sb3_tuned_2threads": lambda steps, seed: run_sb3(steps, seed, tuned=True, threads=2),
}


def child(which: str, steps: int, seed: int) -> dict:
    cmd = [sys.executable, __file__, "--child", which, "--steps", str(steps), "--seed", str(seed)]
    out = subprocess.run(cmd, capture_output=True, text=True, check=False)
    lines = [x for x in out.stdout.splitlines() if x.startswith("RESULT ")]
    if out.returncode != 0 or not lines:
        raise SystemExit(f"{which} failed:\n{out.stderr[-2000:]}")
    return json.loads(lines[-1].removeprefix("RESULT "))


def measure(which: str, short: int, long: int, seed: int, bar: tqdm | None = None) -> dict:
    """Env steps per second over the span between a short and a long run."""
    results = []
    for steps in (short, long):
        if bar is not None:
            bar.set_postfix_str(f"{which}, {steps} env steps")
        results.append(child(which, steps, seed))
        if bar is not None:
            bar.update()
    a, b = results
    result = {"env_steps_per_s": (long - short) / (b["seconds"] - a["seconds"])}
    if "compile_s" in a:  # the short run's process compiles first; the long one's reads the cache
        result["compile_first_s"], result["compile_cached_s"] = a["compile_s"], b["compile_s"]
    for key in ("grad_steps_per_s", "train_round_s", "guidance_round_s", "guided_round_ratio"):
        if key in b:
            result[key] = b[key]
    return result


def report(rates: dict[str, dict], peak: float, flops: float, physics_ms: float) -> None:
    def rate(which: str) -> float:
        return rates[which]["env_steps_per_s"] if which in rates else float("nan")

    for which, r in rates.items():
        line = f"{which:17s} env_steps/s={r['env_steps_per_s']:7.1f}"
        if "grad_steps_per_s" in r:
            g = r["grad_steps_per_s"]
            line += f"  grad_steps/s={g:6.1f} ({g * flops / 1e9:5.1f} GFLOP/s)"
        if "train_round_s" in r:  # the learner's own clock: a median round, outliers aside
            line += f"  round={r['train_round_s']:.2f} s"
        if which == "shepherd_overlap":
            line += "  [2 cores; collects with the actor one round staler than the paper]"
        print(line, flush=True)

    def field(which: str, key: str) -> float:
        return rates.get(which, {}).get(key, float("nan"))

    grad = field("shepherd", "grad_steps_per_s")
    per_round = {w: field(w, "train_round_s") for w in ("shepherd", "shepherd_qfilter")}
    print(
        f"training round (median, learner's clock): none {per_round['shepherd']:.2f} s, "
        f"qfilter {per_round['shepherd_qfilter']:.2f} s"
    )
    print(f"guidance_overhead={per_round['shepherd_qfilter'] / per_round['shepherd'] - 1.0:.3f}")
    work = field("shepherd_qfilter", "guidance_round_s")
    print(
        f"guidance_work={work / per_round['shepherd_qfilter']:.3f}  "
        f"({work:.3f} s of qfilter's round: the guide's actions and Q^G, in one process)"
    )
    in_process = field("shepherd_qfilter", "guided_round_ratio") - 1.0
    print(
        f"guidance_overhead_in_process={in_process:.3f}  (qfilter's round over the same "
        "learner's round without guidance, alternated in one process)"
    )
    print(f"compiled_vs_sync={rate('shepherd_compiled') / rate('shepherd'):.2f}")
    print(
        f"compile_first_s={field('shepherd_compiled', 'compile_first_s'):.1f}  "
        f"compile_cached_s={field('shepherd_compiled', 'compile_cached_s'):.1f}  (the compiled "
        "update's compile, in a process with an empty inductor cache and in the next one)"
    )
    compiled_grad = field("shepherd_compiled", "grad_steps_per_s")
    print(f"peak_fraction_compiled={compiled_grad * flops / 1e9 / peak:.2f}")
    if "shepherd_bf16" in rates:  # against the fp32 peak; off by default (agent/README.md)
        print(f"bf16_vs_compiled={rate('shepherd_bf16') / rate('shepherd_compiled'):.2f}")
    # The compiled update against SB3 in the same run: the figure the goals would read if
    # it were the default (it is not: README, Speed).
    print(f"compiled_vs_sb3={rate('shepherd_compiled') / rate('sb3'):.2f}")
    print(f"compiled_vs_sb3_tuned={rate('shepherd_compiled') / rate('sb3_tuned'):.2f}")
    # The paper's schedule takes one gradient step per env step: at best the step runs at
    # the measured peak and collection costs only the physics.
    step_ms = flops / 1e9 / peak * 1000
    ceiling = 1000 / (step_ms + physics_ms)
    print(
        f"ceiling: a gradient step at the peak {step_ms:.2f} ms + MuJoCo's physics "
        f"{physics_ms:.2f} ms per env step = {ceiling:.1f} env steps/s, the most a "
        "synchronous fp32 learner on one core reaches here"
    )
    print(f"default_vs_ceiling={rate('shepherd') / ceiling:.2f}")
    print(f"default_vs_sb3_tuned={rate('shepherd') / rate('sb3_tuned'):.2f}  (one core each)")
    if "shepherd_2threads" in rates or "sb3_tuned_2threads" in rates:
        two = rate("shepherd_2threads") / rate("sb3_tuned_2threads")
        print(f"two_core_vs_sb3_tuned_two_threads={two:.2f}")
        print(f"two_threads_vs_one={rate('shepherd_2threads') / rate('shepherd'):.2f}")
    print(f"ceiling_vs_sb3={ceiling / rate('sb3'):.2f}")
    print(f"ceiling_vs_sb3_tuned={ceiling / rate('sb3_tuned'):.2f}")
    print(f"sync_vs_sb3={rate('shepherd') / rate('sb3'):.2f}")
    print(f"sync_vs_sb3_tuned={rate('shepherd') / rate('sb3_tuned'):.2f}")
    print(f"peak_fraction={grad * flops / 1e9 / peak:.2f}")
    print(f"overlap_vs_sync={rate('shepherd_overlap') / grad:.2f}")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--short", type=int, default=2000, help="env steps of the short run")
    parser.add_argument("--long", type=int, default=7000, help="env steps of the long run")
    parser.add_argument("--repeats", type=int, default=1, help="median over this many")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--configs", default=",".join(CONFIGS))
    parser.add_argument("--child", choices=CONFIGS + OPTIONAL)
    parser.add_argument("--steps", type=int)
    args = parser.parse_args()
    if args.child:
        print("RESULT " + json.dumps(RUNNERS[args.child](args.steps, args.seed)))
        return
    if args.long <= args.short:
        raise SystemExit("--long must be more than --short")
    configs = [c for c in args.configs.split(",") if c]
    unknown = sorted(set(configs) - set(CONFIGS + OPTIONAL))
    if unknown:
        raise SystemExit(f"unknown configs {unknown}; choose from {', '.join(CONFIGS + OPTIONAL)}")
    flops = td3_step_flops(25, 3, 4)
    peak = peak_gflops()
    physics_ms = physics_ms_per_step()
    print(
        f"{TASK}, paper schedule (1000 x batch 100 per 1000 env steps), 400-300, 1 thread; "
        f"span {args.short} -> {args.long} env steps, {args.repeats} repeat(s); one TD3 "
        f"step = {flops / 1e9:.3f} GFLOP; this CPU's fp32 peak at 1 thread "
        f"{peak:.1f} GFLOP/s (2048^2 matmul)",
        flush=True,
    )
    runs: dict[str, list[dict]] = {c: [] for c in configs}
    # Each compiled config's first process starts from an empty inductor cache of this run's.
    cache = tempfile.TemporaryDirectory()
    os.environ["TORCHINDUCTOR_CACHE_DIR"] = cache.name
    # On stderr, so the printed figures stay as they are.
    with tqdm(total=2 * args.repeats * len(configs), desc="training runs", unit="run") as bar:
        for _ in range(args.repeats):  # interleaved: drift in the machine's load hits all alike
            for which in configs:
                if which in ("shepherd_compiled", "shepherd_bf16"):
                    shutil.rmtree(cache.name, ignore_errors=True)
                runs[which].append(measure(which, args.short, args.long, args.seed, bar))
    rates = {
        which: {k: statistics.median(r[k] for r in rs) for k in rs[0]} for which, rs in runs.items()
    }
    report(rates, peak, flops, physics_ms)


if __name__ == "__main__":
    main()
