"""The update's rate as a training round runs it, for timing two versions of the code.

``update_stacked`` on rounds of 200 seeded random minibatches at the paper's sizes
(FetchPush-v4's 28 inputs and 4 actions, 400-300, batch 100, 1 thread), after one round
of warm-up (and the compile, for ``--update compiled``). Run it once per tree, alternating,
each in its own process, so that both sides see the machine alike::

    for i in 1 2 3; do
      PYTHONPATH=OLD python bench/update_rate.py --update eager --method qfilter
      PYTHONPATH=NEW python bench/update_rate.py --update eager --method qfilter
    done

Prints ``steps_per_second=X`` (the median over ``--rounds``) and every round's rate.
Works with trees from before (``TD3Learner``, in ``agent/td3.py``).
"""

from __future__ import annotations

import argparse
import statistics
import sys
import time

import torch
from update_dump import BATCH, IN, learner_class

STEPS = 200


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--update", default="eager", choices=("eager", "compiled"))
    parser.add_argument("--method", default="none", help="a guidance method's name")
    parser.add_argument("--rounds", type=int, default=8, help="timed rounds of 200 steps")
    args = parser.parse_args()

    from agent.config import TD3Config
    from agent.guidance import method_of
    from agent.td3 import TensorBatch

    torch.set_num_threads(1)
    torch.set_flush_denormal(True)
    torch.manual_seed(0)
    guidance_method = method_of(args.method)
    td3 = learner_class()(TD3Config(), IN, 4, (-50.0, 0.0), update=args.update)
    g = torch.Generator().manual_seed(1)

    def uniform(*shape: int) -> torch.Tensor:
        return torch.rand(*shape, generator=g) * 2 - 1

    n = STEPS
    stacked = TensorBatch(
        x=torch.randn(n, BATCH, IN, generator=g),
        action=uniform(n, BATCH, 4),
        reward=-torch.rand(n, BATCH, generator=g).round(),
        next_x=torch.randn(n, BATCH, IN, generator=g),
        terminated=torch.zeros(n, BATCH),
        guide_action=uniform(n, BATCH, 4) if guidance_method.needs_guide else None,
        q_guide=uniform(n, BATCH) - 1 if guidance_method.needs_guide_q else None,
    )
    weight = 2.0 if guidance_method.needs_guide else 0.0
    if args.update == "compiled":
        started = time.perf_counter()
        warm_up = getattr(td3, "warm_up", None) or td3.compiled.warm_up
        warm_up(
            BATCH,
            guidance_method if guidance_method.needs_guide else None,
            guidance_method.needs_guide_q,
        )
        print(f"compiled in {time.perf_counter() - started:.1f} s", file=sys.stderr)
    td3.update_stacked(stacked, weight, guidance_method)
    rates = []
    for _ in range(args.rounds):
        started = time.perf_counter()
        td3.update_stacked(stacked, weight, guidance_method)
        rates.append(n / (time.perf_counter() - started))
    print(f"{args.update} {args.method}: rounds {[round(r) for r in rates]}")
    print(f"steps_per_second={statistics.median(rates):.1f}")


if __name__ == "__main__":
    main()
