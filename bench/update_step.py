"""The TD3 gradient step alone, eager against compiled (``td3_update``), at 1 thread.

The paper's networks on FetchPush-v4's shapes (observation 25 + goal 3 in, 4 actions,
400-300 hidden, batch 100, the config's TD3 defaults), fed seeded random batches. Both
updates start from the same weights; first they run 20 steps on the same batches and the
largest difference of any parameter, target or Adam moment is printed. Then each times
``--steps`` updates with ``time.perf_counter`` (and the process's CPU time beside it), the
two sides interleaved ``--repeats`` times (so drift in the machine's load hits both
alike), and the medians are reported. The FLOP rate is against this CPU's fp32 peak,
measured here (``throughput.peak_gflops``).

    python bench/update_step.py                    # 1000 steps x 5 repeats, method none
    python bench/update_step.py --method qfilter   # with the BC term against Q^G's values

Its last lines are ``compiled_vs_eager=X`` (the compiled steps/s over the eager) and
``peak_fraction=Y`` (the compiled step's FLOP rate over the peak).
"""

from __future__ import annotations

import argparse
import copy
import statistics
import time

import torch
from throughput import peak_gflops, td3_step_flops

from agent.config import TD3Config
from agent.guidance import BCFilter, filter_of, method_names
from agent.td3 import TD3Learner, TensorBatch

OBS, GOAL, ACT = 25, 3, 4
"""FetchPush-v4's sizes."""


def batches(n: int, batch: int, bc_filter: BCFilter) -> list[TensorBatch]:
    g = torch.Generator().manual_seed(0)
    in_dim = OBS + GOAL

    def uniform(*shape: int) -> torch.Tensor:
        return torch.rand(*shape, generator=g) * 2 - 1

    return [
        TensorBatch(
            x=torch.randn(batch, in_dim, generator=g),
            action=uniform(batch, ACT),
            reward=-torch.rand(batch, generator=g).round(),
            next_x=torch.randn(batch, in_dim, generator=g),
            terminated=torch.zeros(batch),
            guide_action=uniform(batch, ACT) if bc_filter.needs_guide else None,
            q_guide=uniform(batch) - 1 if bc_filter.needs_guide_q else None,
        )
        for _ in range(n)
    ]


def run(
    learner: TD3Learner, data: list[TensorBatch], steps: int, bc_filter: BCFilter
) -> tuple[float, float]:
    """Wall-clock and CPU seconds of this process for ``steps`` updates, cycling
    through ``data``."""
    weight = 2.0 if bc_filter.needs_guide else 0.0
    wall, cpu = time.perf_counter(), time.process_time()
    for k in range(steps):
        learner.update(data[k % len(data)], weight, bc_filter)
    return time.perf_counter() - wall, time.process_time() - cpu


def largest_difference(a: TD3Learner, b: TD3Learner) -> float:
    worst = 0.0
    for name in ("actor", "critic", "actor_target", "critic_target"):
        for p, q in zip(getattr(a, name).parameters(), getattr(b, name).parameters(), strict=True):
            worst = max(worst, float((p - q).detach().abs().max()))
    for name in ("actor_opt", "critic_opt"):
        for p, q in zip(
            getattr(a, name).state.values(), getattr(b, name).state.values(), strict=True
        ):
            for key in ("exp_avg", "exp_avg_sq"):
                worst = max(worst, float((p[key] - q[key]).abs().max()))
    return worst


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--steps", type=int, default=1000, help="updates per timed run")
    parser.add_argument("--repeats", type=int, default=5, help="interleaved runs per side")
    parser.add_argument("--method", default="none", choices=method_names())
    args = parser.parse_args()
    if args.steps < 1 or args.repeats < 1:
        raise SystemExit("--steps and --repeats must be positive")
    torch.set_num_threads(1)
    torch.set_flush_denormal(True)  # as the learner sets it
    bc_filter = filter_of(args.method)
    cfg = TD3Config()
    torch.manual_seed(0)
    eager = TD3Learner(cfg, OBS + GOAL, ACT, (-1 / (1 - cfg.gamma), 0.0))
    compiled = TD3Learner(cfg, OBS + GOAL, ACT, eager.target_bounds, update="compiled")
    compiled.load_state_dict(copy.deepcopy(eager.state_dict()))
    assert compiled.compiled is not None
    started = time.perf_counter()
    compiled.compiled.warm_up(cfg.batch_size, bc_filter if bc_filter.needs_guide else None,
                              bc_filter.needs_guide_q)  # fmt: skip
    print(f"compile: {time.perf_counter() - started:.1f} s", flush=True)
    data = batches(200, cfg.batch_size, bc_filter)
    for learner in (eager, compiled):
        torch.manual_seed(1)
        run(learner, data, 20, bc_filter)
    print(f"max_abs_diff_after_20={largest_difference(eager, compiled):.2e}", flush=True)
    flops = td3_step_flops(OBS, GOAL, ACT, cfg.hidden, cfg.batch_size)
    peak = peak_gflops()
    rates: dict[str, list[float]] = {"eager": [], "compiled": []}
    cpu_rates: dict[str, list[float]] = {"eager": [], "compiled": []}
    for _ in range(args.repeats):
        for name, learner in (("eager", eager), ("compiled", compiled)):
            wall, cpu = run(learner, data, args.steps, bc_filter)
            rates[name].append(args.steps / wall)
            cpu_rates[name].append(args.steps / cpu)
    eager_rate, compiled_rate = (statistics.median(rates[k]) for k in ("eager", "compiled"))
    eager_cpu, compiled_cpu = (statistics.median(cpu_rates[k]) for k in ("eager", "compiled"))
    print(f"method {args.method}, 400-300, batch {cfg.batch_size}, 1 thread; {args.steps} steps "
          f"x {args.repeats} interleaved repeats; one step = {flops / 1e9:.3f} GFLOP; fp32 peak "
          f"at 1 thread {peak:.1f} GFLOP/s")  # fmt: skip
    for name, rate in (("eager", eager_rate), ("compiled", compiled_rate)):
        runs = ", ".join(f"{r:.1f}" for r in rates[name])
        print(f"{name:9s} steps/s={rate:7.1f} ({rate * flops / 1e9:5.1f} GFLOP/s)  runs: {runs}")
    # On a shared machine the wall clock also counts time spent waiting for a core.
    print(f"per CPU second of this process: eager {eager_cpu:.1f} steps/s, compiled "
          f"{compiled_cpu:.1f}: {compiled_cpu / eager_cpu:.2f}x")  # fmt: skip
    print(f"compiled_vs_eager={compiled_rate / eager_rate:.2f}")
    print(f"peak_fraction={compiled_rate * flops / 1e9 / peak:.2f}")


if __name__ == "__main__":
    main()
