"""The TD3 update's state after a fixed set of updates, for comparing two versions of it.

Runs 40 updates at the paper's sizes (FetchPush-v4's 28 inputs and 4 actions, 400-300,
batch 100) on seeded random batches, 20 as a round (``update_stacked``) and 20 one by one
(``update``), and saves every parameter, target, Adam moment, metric and the RNG state::

    PYTHONPATH=OLD_TREE python bench/update_dump.py -o old.pt --method qfilter
    PYTHONPATH=NEW_TREE python bench/update_dump.py -o new.pt --method qfilter
    python bench/update_dump.py --compare old.pt new.pt       # max_difference=0.0: the same

Works with trees from before (``TD3Learner``, in ``agent/td3.py``). Prints
``max_difference=X`` (the largest absolute difference of any tensor, inf where a non-tensor
or a key differs) with ``--compare``.
"""

from __future__ import annotations

import argparse
import sys
import time
from typing import Any

import torch

IN, ACT, BATCH, STEPS = 28, 4, 100, 40


def learner_class() -> Any:
    try:
        from agent.td3_networks import TD3Networks
    except ImportError:  # the layouts before: TD3Learner in agent/td3.py or td3_learner.py
        try:
            from agent.td3_learner import TD3Learner as TD3Networks  # type: ignore[no-redef]
        except ImportError:
            from agent.td3 import TD3Learner as TD3Networks  # type: ignore[attr-defined,no-redef]
    return TD3Networks


def dump(update: str, method: str, out: str) -> None:
    from agent.config import TD3Config
    from agent.guidance import method_of
    from agent.td3 import TensorBatch

    torch.set_num_threads(1)
    torch.set_flush_denormal(True)
    torch.manual_seed(0)
    guidance_method = method_of(method)
    td3 = learner_class()(TD3Config(), IN, ACT, (-50.0, 0.0), update=update)
    g = torch.Generator().manual_seed(1)

    def uniform(*shape: int) -> torch.Tensor:
        return torch.rand(*shape, generator=g) * 2 - 1

    n = STEPS
    stacked = TensorBatch(
        x=torch.randn(n, BATCH, IN, generator=g),
        action=uniform(n, BATCH, ACT),
        reward=-torch.rand(n, BATCH, generator=g).round(),
        next_x=torch.randn(n, BATCH, IN, generator=g),
        terminated=torch.zeros(n, BATCH),
        guide_action=uniform(n, BATCH, ACT) if guidance_method.needs_guide else None,
        q_guide=uniform(n, BATCH) * 3 - 1 if guidance_method.needs_guide_q else None,
    )
    weight = 2.0 if guidance_method.needs_guide else 0.0

    def part(select: Any) -> Any:
        fields: dict[str, Any] = {
            k: None if t is None else t[select] for k, t in vars(stacked).items()
        }
        return TensorBatch(**fields)

    if update == "compiled":
        guide = guidance_method if guidance_method.needs_guide else None
        warm_up = getattr(td3, "warm_up", None) or td3.compiled.warm_up
        started = time.perf_counter()
        warm_up(BATCH, guide, guidance_method.needs_guide_q)
        print(f"compiled in {time.perf_counter() - started:.1f} s", file=sys.stderr)
    torch.manual_seed(5)
    half = n // 2
    round_metrics = td3.update_stacked(part(slice(0, half)), weight, guidance_method)
    flat = {k: torch.cat([v.reshape(-1) for v in vs]) for k, vs in round_metrics.items()}
    single = [td3.update(part(k), weight, guidance_method) for k in range(half, n)]
    state = {"state": td3.state_dict(), "round": flat, "single": single}
    torch.save({**state, "rng": torch.get_rng_state()}, out)
    print(f"wrote {out}")


def difference(a: Any, b: Any) -> float:
    """The largest absolute difference between two nested structures of tensors."""
    if isinstance(a, dict):
        if a.keys() != b.keys():
            return float("inf")
        return max((difference(a[k], b[k]) for k in a), default=0.0)
    if isinstance(a, list | tuple):
        if len(a) != len(b):
            return float("inf")
        return max((difference(x, y) for x, y in zip(a, b, strict=True)), default=0.0)
    if isinstance(a, torch.Tensor):
        if a.shape != b.shape:
            return float("inf")
        if not a.is_floating_point():
            return 0.0 if torch.equal(a, b) else float("inf")
        return float((a.double() - b.double()).abs().max()) if a.numel() else 0.0
    return 0.0 if a == b else float("inf")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("-o", "--out", help="where the state goes")
    parser.add_argument("--update", default="eager", choices=("eager", "compiled"))
    parser.add_argument("--method", default="qfilter", help="a guidance method's name")
    parser.add_argument("--compare", nargs=2, metavar="FILE", help="two dumps to compare")
    args = parser.parse_args()
    if args.compare:
        a, b = (torch.load(f, weights_only=False) for f in args.compare)
        print(f"max_difference={difference(a, b)}")
    elif args.out:
        dump(args.update, args.method, args.out)
    else:
        parser.error("give -o FILE, or --compare A B")


if __name__ == "__main__":
    main()
