"""Compare the metrics of runs field by field, leaving out the timing fields.

A change that should not move the learner (a restructuring, a new home for a function) is
checked by training the same seeded runs before and after it and comparing their
``metrics.jsonl``::

    python bench/same_metrics.py runs/before/push runs/after/push [--tolerance 0]

Prints one line per run pair, ``same`` or the first fields that differ (row, key, the two
values), and ``same_runs=K/N``; exits 1 where any pair differs beyond the tolerance.
"""

from __future__ import annotations

import argparse
import json
import math
import sys
from pathlib import Path

TIMING_SUFFIXES = ("_time", "_seconds", "per_second", "_s")
"""How the keys that hold times or rates end (``wall_time``, ``train_seconds``,
``steps_per_second``): they differ from run to run."""


def is_timing(key: str) -> bool:
    return key.endswith(TIMING_SUFFIXES) or "compile" in key


def rows(run: Path) -> list[dict]:
    with (run / "metrics.jsonl").open() as f:
        return [json.loads(line) for line in f if line.strip()]


def differences(a: list[dict], b: list[dict], tolerance: float) -> list[str]:
    """What differs between two runs' rows, in order; empty when they agree."""
    out = []
    if len(a) != len(b):
        out.append(f"{len(a)} rows against {len(b)}")
    for i, (ra, rb) in enumerate(zip(a, b, strict=False)):
        keys = sorted((set(ra) | set(rb)) - {k for k in set(ra) | set(rb) if is_timing(k)})
        for key in keys:
            va, vb = ra.get(key), rb.get(key)
            if isinstance(va, float) and isinstance(vb, float | int):
                same = va == vb or (math.isnan(va) and math.isnan(float(vb)))
                same = same or abs(va - vb) <= tolerance * max(1.0, abs(va))
            else:
                same = va == vb
            if not same:
                out.append(f"row {i} ({ra.get('kind')}, {ra.get('env_steps')}) {key}: {va} != {vb}")
    return out


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("before", type=Path, help="a run directory, or a folder of them")
    parser.add_argument("after", type=Path, help="the same, after the change")
    parser.add_argument(
        "--tolerance", type=float, default=0.0, help="relative difference allowed (default 0)"
    )
    args = parser.parse_args(argv)
    pairs = (
        [(args.before, args.after)]
        if (args.before / "metrics.jsonl").exists()
        else [(p, args.after / p.name) for p in sorted(args.before.iterdir()) if p.is_dir()]
    )
    same = 0
    for before, after in pairs:
        found = differences(rows(before), rows(after), args.tolerance)
        same += not found
        shown = "; ".join(found[:4]) + (f"; ... {len(found) - 4} more" if len(found) > 4 else "")
        print(f"{before.name}: {'same' if not found else shown}")
    print(f"same_runs={same}/{len(pairs)}")
    return 0 if same == len(pairs) else 1


if __name__ == "__main__":
    sys.exit(main())
