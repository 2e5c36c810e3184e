"""A grid through today's local runner against the same grid on a two-node Ray cluster,
both on this machine, back to back: what placing cells through Ray costs.

The cluster is real (``ray start --head`` and a second ``ray start``, one CPU each) and
runs in a network namespace with loopback only, as the tests' does. On one machine the
cluster has no more cores than the local runner, so the two should take about as long;
what a real cluster adds is its nodes' cores. Prints each wall time and
``cluster_vs_local`` (cluster seconds over local seconds; 1.0 is the same).

    python bench/cluster_grid.py --cells 8 --steps 2000
"""

from __future__ import annotations

import argparse
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

from tests.service.placement.loopback_cluster import loopback_cluster, why_not  # noqa: E402


def grid(out: Path, task: str, cells: int, steps: int, *extra: str) -> list[str]:
    seeds = ",".join(str(s) for s in range(cells))
    return [
        sys.executable, "-m", "clients.cli", "experiment", "--tasks", task,
        "--methods", "none", "--seeds", seeds, "--steps", str(steps),
        "--out", str(out), "--no-progress", *extra,
    ]  # fmt: skip


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--cells", type=int, default=8)
    parser.add_argument("--steps", type=int, default=2000)
    parser.add_argument("--task", default="FetchReach-v4")
    args = parser.parse_args()
    if (reason := why_not()) is not None:
        print(f"cluster_grid: cannot start a loopback cluster: {reason}", file=sys.stderr)
        return 2
    with tempfile.TemporaryDirectory(prefix="cluster-grid") as tmp:
        work = Path(tmp)
        t0 = time.perf_counter()
        local = subprocess.run(
            grid(work / "local", args.task, args.cells, args.steps, "--parallel", "2"),
            capture_output=True,
            text=True,
        )
        local_s = time.perf_counter() - t0
        if local.returncode != 0:
            print(local.stdout[-2000:], local.stderr[-2000:], file=sys.stderr)
            return 1
        t0 = time.perf_counter()
        with loopback_cluster(cpus=(1, 1)) as cluster:
            start_s = time.perf_counter() - t0
            t1 = time.perf_counter()
            on_ray = cluster.run(
                grid(work / "ray", args.task, args.cells, args.steps, "--ray", cluster.address),
                timeout=3600,
            )
            cluster_s = time.perf_counter() - t1
        if on_ray.returncode != 0:
            print(on_ray.stdout[-2000:], on_ray.stderr[-2000:], file=sys.stderr)
            return 1
    print(f"cells={args.cells} steps={args.steps} task={args.task}")
    print(f"local_s={local_s:.1f} (--parallel 2)")
    print(f"cluster_s={cluster_s:.1f} (2 nodes x 1 CPU; starting the cluster: {start_s:.1f} s)")
    print(f"cluster_vs_local={cluster_s / local_s:.3f}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
