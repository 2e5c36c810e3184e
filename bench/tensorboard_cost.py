"""What writing the metrics rows as TensorBoard scalars costs a training round.

A real run at the paper's settings (1000 env steps and 1000 gradient steps of batch 100 a
round, 400-300 networks, one torch thread) on FetchPush-v4, trained as ``shepherd train``
trains it, with the event file on (``tensorboard: true``, the default). Every row's
mirror (``TensorBoardLog.write``, what ``RunDirectory.append_metrics`` adds to writing
metrics.jsonl) is timed by ``time.perf_counter`` on the training thread: the hand-over to
tensorboardX's writer thread. Then the run's rows are written again into a scratch
directory until the writer has closed its file, ``--rewrites`` times: the whole cost of a
row, the writer thread's serialisation and file writes included.

    python bench/tensorboard_cost.py                  # 5 rounds, 10 test pairs
    python bench/tensorboard_cost.py --steps 10000 --set schedule.test_set_size=100

It prints the median round's seconds, a train row's scalars and their hand-over and whole
cost in milliseconds, and last, exactly ``tensorboard_cost_fraction=X``: the median
hand-over of a train row over the median round (0: free).
"""

from __future__ import annotations

import argparse
import statistics
import tempfile
import time
from pathlib import Path
from typing import Any

from agent import tensorboard_log
from agent.config import TrainConfig
from agent.run_dir import RunDirectory
from clients.cli.spec import parse_sets
from service.runs.compose import start_run

TASK = "FetchPush-v4"


def timed_run(run_dir: Path, cfg: TrainConfig) -> tuple[list[dict[str, Any]], list[float]]:
    """Train the run; its metrics rows, and the seconds each row's mirror took."""
    seconds: list[float] = []
    write = tensorboard_log.TensorBoardLog.write

    def timed(self: tensorboard_log.TensorBoardLog, row: dict[str, Any]) -> None:
        started = time.perf_counter()
        write(self, row)
        seconds.append(time.perf_counter() - started)

    tensorboard_log.TensorBoardLog.write = timed  # type: ignore[method-assign]
    try:
        trainer, _ = start_run(run_dir, cfg)
        try:
            trainer.train()
        finally:
            trainer.close()
    finally:
        tensorboard_log.TensorBoardLog.write = write  # type: ignore[method-assign]
    return RunDirectory.open(run_dir).read_metrics(), seconds


def whole_cost(rows: list[dict[str, Any]], rewrites: int) -> float:
    """Seconds per row of writing ``rows`` until the event file is closed, the best of
    ``rewrites`` passes (the least disturbed by other work on the machine)."""
    best = float("inf")
    for _ in range(rewrites):
        with tempfile.TemporaryDirectory() as scratch:
            started = time.perf_counter()
            tensorboard_log.TensorBoardLog(Path(scratch), rows).close()
            best = min(best, (time.perf_counter() - started) / len(rows))
    return best


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--steps", type=int, default=5000, help="env steps of the run")
    parser.add_argument("--rewrites", type=int, default=5, help="passes of the whole-cost rewrite")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument(
        "--set", action="append", default=[], help="section.field=value, as shepherd train"
    )
    args = parser.parse_args()
    cfg = TrainConfig.build({"task": TASK, "steps": args.steps, "seed": args.seed})
    cfg = cfg.with_overrides({"schedule.test_set_size": 10, **parse_sets(args.set)})
    with tempfile.TemporaryDirectory() as scratch:
        rows, seconds = timed_run(Path(scratch) / "run", cfg)
    kinds = [row["kind"] for row in rows]
    train_rows = [r for r in rows if r["kind"] == "train"]
    train_seconds = [s for s, kind in zip(seconds, kinds, strict=True) if kind == "train"]
    # A full round trains; the first rounds before learning_starts only collect.
    every = cfg.schedule.train_every
    rounds = [every / r["steps_per_second"] for r in train_rows if r["gradient_steps"]]
    round_s = statistics.median(rounds)
    hand_over = statistics.median(train_seconds)
    whole = whole_cost(rows, args.rewrites)
    print(f"{TASK}: {len(train_rows)} rounds, median full round {round_s:.2f} s")
    print(
        f"a train row: {len(tensorboard_log.scalars(train_rows[-1]))} scalars, hand-over "
        f"{1000 * hand_over:.2f} ms (median; max {1000 * max(train_seconds):.2f} ms), whole "
        f"cost {1000 * whole:.2f} ms a row (the writer thread's included)"
    )
    print(f"tensorboard_cost_fraction={hand_over / round_s:.2e}")


if __name__ == "__main__":
    main()
