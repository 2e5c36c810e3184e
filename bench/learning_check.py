"""The learning check for a change to the update's arithmetic (compiled, fused, reordered):
does the candidate learn as the baseline does, measured against how much seeds of the
baseline disagree with each other?

A change of rounding moves single evaluations by as much as seeds do, so no evaluation is
expected to repeat. What the check asks instead, per task:

- the candidate's mean test success (over every evaluation of seeds 0-2) is within the
  *band*: the gap between the baseline's seeds 0-2 and its seeds 3-5, eager against eager
  with different seeds;
- no seed's final evaluation, on either side, is below the other side's worst seed by more
  than 0.05.

Tasks (the speed issue's): FetchPickAndPlace-v4 with ``qfilter`` to 50k env steps and
FetchPush-v4 with ``qfilter-min`` to 100k, evaluated every 10k. Every run is an ordinary
run directory of an experiment grid under ``--out`` (``baseline/`` with seeds 0-5,
``candidate/`` with seeds 0-2), trained in parallel and resumed on a rerun, so the check
can be run in pieces; ``--report-only`` judges what is stored::

    python bench/learning_check.py --out runs/learning-check            # compiled vs eager
    python bench/learning_check.py --out runs/lc-bf16 --candidate td3_precision=bf16
    python bench/learning_check.py --out runs/lc-smoke --scale 0.02     # a smoke run

The budget: 9 runs of 50k and 9 of 100k env steps, about 2.5 hours of one core at the
default's rate. Prints each run's evaluations, each task's means, band and worst final
evaluations, and last ``learning_check=pass`` or ``learning_check=fail`` (exit 1 on fail).
"""

from __future__ import annotations

import argparse
import os
import statistics
import sys
from dataclasses import dataclass
from pathlib import Path

from agent.config import ConfigError
from agent.run_dir import RunDirectory
from clients.cli.spec import parse_sets
from service.runs.experiment import Cell, GridSpec, build_cells, run_grid, validate_cells

TASKS: tuple[tuple[str, str, int], ...] = (
    ("FetchPickAndPlace-v4", "qfilter", 50_000),
    ("FetchPush-v4", "qfilter-min", 100_000),
)
"""(task, method, env steps) of each part of the check."""

SEEDS = (0, 1, 2)
BAND_SEEDS = (3, 4, 5)
FINAL_SLACK = 0.05
"""How far a seed's final evaluation may fall below the other side's worst seed."""


@dataclass(frozen=True)
class Side:
    """One side's runs of one task: each seed's test success at every evaluation."""

    success: dict[int, list[float]]

    def mean(self, seeds: tuple[int, ...]) -> float:
        """Mean test success over the evaluations and seeds named."""
        return statistics.fmean(v for s in seeds for v in self.success[s])

    def finals(self, seeds: tuple[int, ...]) -> dict[int, float]:
        return {s: self.success[s][-1] for s in seeds}


@dataclass(frozen=True)
class Verdict:
    task: str
    baseline: float
    band_side: float
    candidate: float
    worst_final_baseline: float
    worst_final_candidate: float
    failures: tuple[str, ...]

    @property
    def band(self) -> float:
        return abs(self.baseline - self.band_side)

    @property
    def passed(self) -> bool:
        return not self.failures


def judge(task: str, baseline: Side, candidate: Side) -> Verdict:
    """The check's two rules on one task's stored evaluations."""
    base, other, cand = baseline.mean(SEEDS), baseline.mean(BAND_SEEDS), candidate.mean(SEEDS)
    band = abs(base - other)
    failures = []
    if abs(cand - base) > band:
        failures.append(
            f"mean {cand:.3f} is {abs(cand - base):.3f} from the baseline's {base:.3f}, "
            f"outside the band {band:.3f}"
        )
    finals_base, finals_cand = baseline.finals(SEEDS), candidate.finals(SEEDS)
    for name, mine, theirs in (
        ("candidate", finals_cand, finals_base),
        ("baseline", finals_base, finals_cand),
    ):
        floor = min(theirs.values()) - FINAL_SLACK
        for seed, final in mine.items():
            if final < floor:
                failures.append(
                    f"{name} seed {seed}'s final {final:.2f} is below the other side's "
                    f"worst seed ({min(theirs.values()):.2f}) by more than {FINAL_SLACK}"
                )
    return Verdict(
        task,
        base,
        other,
        cand,
        min(finals_base.values()),
        min(finals_cand.values()),
        tuple(failures),
    )


def side_of(cells: list[Cell]) -> Side:
    """Each cell's test success at its evaluations, by seed."""
    success = {}
    for cell in cells:
        rows = RunDirectory.open(cell.run_dir).read_metrics()
        success[cell.seed] = [float(r["success_rate"]) for r in rows if r["kind"] == "eval"]
        if not success[cell.seed]:
            raise SystemExit(f"{cell.run_dir} holds no evaluation")
    return Side(success)


def grids(
    out: Path, baseline: dict, candidate: dict, scale: float, eval_every: int
) -> dict[str, dict[str, list[Cell]]]:
    """Per task, per side, its cells (validated configs and run directories)."""
    found: dict[str, dict[str, list[Cell]]] = {}
    for task, method, steps in TASKS:
        budget = max(1, round(steps * scale))
        every = max(1, min(eval_every, round(eval_every * scale)))
        found[task] = {}
        for side, settings, seeds in (
            ("baseline", baseline, SEEDS + BAND_SEEDS),
            ("candidate", candidate, SEEDS),
        ):
            spec = GridSpec((task,), (method,), seeds, budget, every, settings)
            found[task][side] = build_cells(spec, out / side)
    return found


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--out", required=True, help="the check's runs (rerun to resume)")
    parser.add_argument(
        "--candidate",
        action="append",
        default=[],
        metavar="KEY=VALUE",
        help="a setting of the candidate's runs (repeatable; default td3_update=compiled)",
    )
    parser.add_argument(
        "--baseline",
        action="append",
        default=[],
        metavar="KEY=VALUE",
        help="a setting of the baseline's runs (repeatable; default td3_update=eager)",
    )
    parser.add_argument("--eval-every", type=int, default=10_000, help="env steps")
    parser.add_argument(
        "--scale", type=float, default=1.0, help="every budget times this (a smoke run: 0.02)"
    )
    parser.add_argument(
        "--parallel", type=int, default=None, help="runs at once (default: one per core)"
    )
    parser.add_argument(
        "--report-only", action="store_true", help="judge the stored runs; train nothing"
    )
    args = parser.parse_args()
    try:
        candidate = parse_sets(args.candidate or ["td3_update=compiled"])
        baseline = parse_sets(args.baseline or ["td3_update=eager"])
        cells = grids(Path(args.out), baseline, candidate, args.scale, args.eval_every)
        every = [c for sides in cells.values() for side in sides.values() for c in side]
        states = validate_cells(every)
    except ConfigError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    if not args.report_only:
        parallel = args.parallel or len(os.sched_getaffinity(0))
        complete = sum(s == "complete" for s in states.values())
        print(f"{len(every)} runs ({complete} complete), {parallel} at once", flush=True)
        failed = run_grid(every, parallel, on_event=lambda msg: print(msg, flush=True))
        if failed:
            print(f"{len(failed)} run(s) failed; see their logs", file=sys.stderr)
            return 1
    elif any(s != "complete" for s in states.values()):
        missing = sum(s != "complete" for s in states.values())
        print(f"error: {missing} of {len(every)} runs are not complete", file=sys.stderr)
        return 2

    print(f"baseline {baseline}, candidate {candidate}")
    verdicts = []
    for task, sides in cells.items():
        base, cand = side_of(sides["baseline"]), side_of(sides["candidate"])
        for name, side in (("baseline", base), ("candidate", cand)):
            for seed, values in sorted(side.success.items()):
                print(f"  {task} {name} seed {seed}: {' '.join(f'{v:.2f}' for v in values)}")
        v = judge(task, base, cand)
        verdicts.append(v)
        print(
            f"{task}: mean success baseline {v.baseline:.3f} (seeds 3-5: {v.band_side:.3f}, "
            f"band {v.band:.3f}), candidate {v.candidate:.3f}; worst final evaluation "
            f"baseline {v.worst_final_baseline:.2f}, candidate {v.worst_final_candidate:.2f}"
        )
        for why in v.failures:
            print(f"  fails: {why}")
    passed = all(v.passed for v in verdicts)
    print(f"learning_check={'pass' if passed else 'fail'}")
    return 0 if passed else 1


if __name__ == "__main__":
    sys.exit(main())
