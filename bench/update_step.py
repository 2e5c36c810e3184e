"""The TD3 gradient step alone, eager against compiled (``td3_update``), at 1 thread or more.

The paper's networks on FetchPush-v4's shapes (observation 25 + goal 3 in, 4 actions,
400-300 hidden, batch 100, the config's TD3 defaults), fed seeded random batches. Four
sides, all from the same weights:

- ``eager``: the default update as a training round runs it (``update_stacked``);
- ``compiled``: the compiled update step by step (one graph call per step);
- ``units``: the compiled update as a training round runs it (``update_stacked``: the
  policy delay's two steps in one graph call);
- ``bf16``: ``units`` with ``td3_precision: bf16`` (matrix products in bfloat16).

First all run 20 steps on the same batches and the largest difference from eager of any
parameter, target or Adam moment is printed. Then each times ``--steps`` updates with
``time.perf_counter`` (and the process's CPU time beside it), the sides interleaved
``--repeats`` times (so drift in the machine's load hits all alike), and the medians are
reported. The FLOP rate is against this CPU's fp32 peak, measured here
(``throughput.peak_gflops``).

    python bench/update_step.py                    # 1000 steps x 5 repeats, method none
    python bench/update_step.py --method qfilter   # with the BC term against Q^G's values
    python bench/update_step.py --sides eager,units

Its last lines are ``compiled_vs_eager=X`` (the compiled update's steps/s as a round runs
it, ``units``, over the eager) and ``peak_fraction=Y`` (its FLOP rate over the fp32 peak).
"""

from __future__ import annotations

import argparse
import copy
import dataclasses
import statistics
import time

import torch
from throughput import peak_gflops, td3_step_flops

from agent.config import TD3Config
from agent.guidance import GuidanceMethod, method_names, method_of
from agent.td3 import TensorBatch
from agent.td3_networks import TD3Networks

OBS, GOAL, ACT = 25, 3, 4
"""FetchPush-v4's sizes."""


def batches(n: int, batch: int, guidance_method: GuidanceMethod) -> list[TensorBatch]:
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
            guide_action=uniform(batch, ACT) if guidance_method.needs_guide else None,
            q_guide=uniform(batch) - 1 if guidance_method.needs_guide_q else None,
        )
        for _ in range(n)
    ]


def stack(data: list[TensorBatch]) -> TensorBatch:
    """The minibatches as one ``[n, B, ...]`` batch, as a round samples them."""
    columns: dict[str, torch.Tensor | None] = {}
    for field in dataclasses.fields(TensorBatch):
        values = [getattr(b, field.name) for b in data]
        columns[field.name] = None if values[0] is None else torch.stack(values)
    return TensorBatch(**columns)  # type: ignore[arg-type]


def run(
    learner: TD3Networks, data: list[TensorBatch], steps: int, guidance_method: GuidanceMethod
) -> tuple[float, float]:
    """Wall-clock and CPU seconds of this process for ``steps`` updates, cycling
    through ``data``."""
    weight = 2.0 if guidance_method.needs_guide else 0.0
    wall, cpu = time.perf_counter(), time.process_time()
    for k in range(steps):
        learner.update(data[k % len(data)], weight, guidance_method)
    return time.perf_counter() - wall, time.process_time() - cpu


def largest_difference(a: TD3Networks, b: TD3Networks) -> float:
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


SIDES = ("eager", "compiled", "units", "bf16")


def learners(cfg: TD3Config, sides: list[str]) -> dict[str, TD3Networks]:
    """One learner per side, all with the eager one's weights."""
    torch.manual_seed(0)
    eager = TD3Networks(cfg, OBS + GOAL, ACT, (-1 / (1 - cfg.gamma), 0.0))
    out = {"eager": eager}
    for side in sides:
        if side != "eager":
            update, precision = "compiled", "bf16" if side == "bf16" else "fp32"
            out[side] = TD3Networks(cfg, OBS + GOAL, ACT, eager.target_bounds, update, precision)
            out[side].load_state_dict(copy.deepcopy(eager.state_dict()))
    return out


def timed(
    side: str,
    learner: TD3Networks,
    data: list[TensorBatch],
    stacked: TensorBatch,
    steps: int,
    guidance_method: GuidanceMethod,
) -> tuple[float, float]:
    """``run`` for the compiled update step by step; ``update_stacked`` in rounds of
    ``len(data)`` for the others, as training runs them."""
    if side == "compiled":
        return run(learner, data, steps, guidance_method)
    weight = 2.0 if guidance_method.needs_guide else 0.0
    wall, cpu = time.perf_counter(), time.process_time()
    for _ in range(steps // len(data)):
        learner.update_stacked(stacked, weight, guidance_method)
    return time.perf_counter() - wall, time.process_time() - cpu


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--steps", type=int, default=1000, help="updates per timed run")
    parser.add_argument("--repeats", type=int, default=5, help="interleaved runs per side")
    parser.add_argument("--method", default="none", choices=method_names())
    parser.add_argument("--sides", default=",".join(SIDES), help="a subset of " + ",".join(SIDES))
    parser.add_argument(
        "--threads", type=int, default=1, help="torch threads (default 1, the runs' default)"
    )
    args = parser.parse_args()
    sides = ["eager"] + [s for s in args.sides.split(",") if s and s != "eager"]
    if args.steps < 200 or args.repeats < 1 or set(sides) - set(SIDES):
        raise SystemExit(f"--steps at least 200, --repeats positive, --sides from {SIDES}")
    torch.set_num_threads(args.threads)
    torch.set_flush_denormal(True)  # as the learner sets it
    guidance_method = method_of(args.method)
    cfg = TD3Config()
    sided = learners(cfg, sides)
    guide = guidance_method if guidance_method.needs_guide else None
    for side, learner in sided.items():
        if learner.compiled is not None:
            started = time.perf_counter()
            learner.warm_up(
                cfg.batch_size, guide, guidance_method.needs_guide_q, units=side != "compiled"
            )
            print(f"compile {side}: {time.perf_counter() - started:.1f} s", flush=True)
    data = batches(200, cfg.batch_size, guidance_method)
    stacked = stack(data)
    first20 = stack(data[:20])
    for side, learner in sided.items():
        torch.manual_seed(1)
        if side == "compiled":
            run(learner, data, 20, guidance_method)
        else:
            learner.update_stacked(
                first20, 2.0 if guidance_method.needs_guide else 0.0, guidance_method
            )
        if side != "eager":
            diff = largest_difference(sided["eager"], learner)
            print(f"max_abs_diff_after_20 {side}={diff:.2e}", flush=True)
    flops = td3_step_flops(OBS, GOAL, ACT, cfg.hidden, cfg.batch_size)
    peak = peak_gflops()
    rates: dict[str, list[float]] = {side: [] for side in sides}
    cpu_rates: dict[str, list[float]] = {side: [] for side in sides}
    steps = args.steps // len(data) * len(data)
    for repeat in range(args.repeats):
        for side in sides if repeat % 2 == 0 else sides[::-1]:
            wall, cpu = timed(side, sided[side], data, stacked, steps, guidance_method)
            rates[side].append(steps / wall)
            cpu_rates[side].append(steps / cpu)
    median = {side: statistics.median(r) for side, r in rates.items()}
    print(
        f"method {args.method}, 400-300, batch {cfg.batch_size}, {args.threads} thread(s); "
        f"{steps} steps "
        f"x {args.repeats} interleaved repeats; one step = {flops / 1e9:.3f} GFLOP; fp32 peak "
        f"at 1 thread {peak:.1f} GFLOP/s"
    )
    for side in sides:
        runs = ", ".join(f"{r:.1f}" for r in rates[side])
        ratios = sorted(a / b for a, b in zip(rates[side], rates["eager"], strict=True))
        cpu = statistics.median(cpu_rates[side])
        print(
            f"{side:9s} steps/s={median[side]:7.1f} ({median[side] * flops / 1e9:5.1f} GFLOP/s)"
            f"  vs eager {statistics.median(ratios):.2f} ({ratios[0]:.2f}-{ratios[-1]:.2f})"
            f"  per CPU s {cpu:.1f}  runs: {runs}"
        )
    # On a shared machine the wall clock also counts time spent waiting for a core.
    best = "units" if "units" in median else sides[-1]
    print(f"compiled_vs_eager={median[best] / median['eager']:.2f}")
    print(f"peak_fraction={median[best] * flops / 1e9 / peak:.2f}")


if __name__ == "__main__":
    main()
