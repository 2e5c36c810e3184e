"""``shepherd experiment --ray``: a grid's cells placed by a real two-node Ray cluster on
loopback, in a network namespace of the test's own."""

import os
import re
import signal
import subprocess
import sys
from pathlib import Path

import pytest

from agent.run_dir import RunDirectory
from tests.service.live import wait_for
from tests.service.placement.loopback_cluster import loopback_cluster, why_not

pytestmark = pytest.mark.skipif(why_not() is not None, reason=str(why_not()))

TINY = [
    "--set", "td3.hidden=[32,32]",
    "--set", "schedule.train_every=100",
    "--set", "schedule.gradient_steps=10",
    "--set", "schedule.learning_starts=100",
    "--set", "schedule.test_set_size=2",
    "--set", "replay.capacity=5000",
    "--set", "schedule.checkpoint_every=100",
    "--no-progress",
]  # fmt: skip


def grid_argv(out, address, seeds="0,1,2,3"):
    return [
        sys.executable, "-m", "clients.cli", "experiment",
        "--tasks", "FetchReach-v4", "--methods", "none", "--seeds", seeds,
        "--steps", "200", "--eval-every", "100", "--out", str(out), "--ray", address, *TINY,
    ]  # fmt: skip


def test_a_grid_spreads_over_both_nodes_and_resumes(tmp_path, monkeypatch):
    monkeypatch.setenv("SHEPHERD_CACHE", str(tmp_path / "cache"))
    out = tmp_path / "grid"
    with loopback_cluster(cpus=(1, 1)) as cluster:
        nodes = cluster.nodes()
        assert len(nodes) == 2
        assert {n["ip"] for n in nodes} == {"127.0.0.1"}  # nothing past loopback
        done = cluster.run(grid_argv(out, cluster.address), timeout=600)
        assert done.returncode == 0, done.stdout + done.stderr
        printed = done.stdout + done.stderr
        assert "placed by the Ray cluster at 127.0.0.1:6390 (2 nodes, 2 CPUs)" in printed
        placed = dict(
            re.findall(r"FetchReach-v4 none seed (\d) runs on node (\S+ \(\w+\))", printed)
        )
        assert sorted(placed) == ["0", "1", "2", "3"]
        ids = {n["id"][:8] for n in nodes}
        assert {p.split("(")[1].rstrip(")") for p in placed.values()} == ids  # both nodes
        for seed in range(4):
            rows = RunDirectory(
                out / "runs" / "FetchReach-v4" / "none" / f"seed{seed}"
            ).read_metrics()
            steps = [(r["kind"], r["env_steps"]) for r in rows]
            assert len(steps) == len(set(steps))  # every row once
            assert ("eval", 200) in steps
            run = RunDirectory.open(out / "runs/FetchReach-v4/none" / f"seed{seed}")
            assert run.load_config().seed == seed

        # Storage the nodes cannot write is refused before anything starts, in one line.
        refused = cluster.run(grid_argv(Path("/proc/shepherd-grid"), cluster.address), timeout=300)
        assert refused.returncode != 0
        last = refused.stderr.strip().splitlines()[-1]
        assert last.startswith("shepherd: error: --out '/proc/shepherd-grid': cannot make it")
        assert "Traceback" not in refused.stderr

        # A rerun skips what is complete and trains the cell it did not have.
        again = cluster.run(grid_argv(out, cluster.address, seeds="0,1,2,3,4"), timeout=600)
        assert again.returncode == 0, again.stdout + again.stderr
        assert "4 of 5 runs already complete" in again.stdout + again.stderr
        assert (out / "runs/FetchReach-v4/none/seed4/metrics.jsonl").exists()


def test_without_a_cluster_it_says_so_in_one_line(tmp_path):
    with loopback_cluster(cpus=()) as cluster:  # a namespace with no Ray in it
        done = cluster.run(grid_argv(tmp_path / "g", "127.0.0.1:6390", seeds="0"), timeout=300)
    assert done.returncode != 0
    error = done.stderr.strip().splitlines()
    assert error[-1].startswith("shepherd: error: cannot join the Ray cluster at '127.0.0.1:6390'")
    assert "Traceback" not in done.stderr


@pytest.mark.slow  # over a minute; run with -m slow
def test_a_cell_whose_node_is_lost_resumes_on_another(tmp_path, monkeypatch):
    """The node's raylet SIGKILLed mid-run: the cell goes back to Ray and resumes from its
    checkpoint on a node that joins later, each metrics row once."""
    monkeypatch.setenv("SHEPHERD_CACHE", str(tmp_path / "cache"))
    out = tmp_path / "grid"
    run_dir = out / "runs/FetchReach-v4/none/seed0"
    # The head has no CPUs, so the cell can only run on the nodes added below.
    with loopback_cluster(cpus=(0,)) as cluster:
        doomed = cluster.add_node(1)
        argv = grid_argv(out, cluster.address, seeds="0")
        argv[argv.index("200")] = "1500"  # --steps: long enough to be cut off
        log = open(tmp_path / "grid.log", "wb")  # noqa: SIM115
        grid = cluster.popen(argv, stdout=log, stderr=subprocess.STDOUT)
        wait_for("a checkpoint", lambda: (run_dir / "checkpoint.pt").exists(), 300)
        os.kill(doomed, signal.SIGKILL)
        cluster.add_node(1)
        assert grid.wait(timeout=600) == 0, (tmp_path / "grid.log").read_text()[-3000:]
        log.close()
    printed = (tmp_path / "grid.log").read_text()
    assert "lost with its node" in printed and "resuming FetchReach-v4 none seed 0" in printed
    nodes = re.findall(r"seed 0 runs on node (\S+ \(\w+\))", printed)
    assert len(nodes) == 2 and nodes[0] != nodes[1]  # resumed elsewhere
    steps = [(r["kind"], r["env_steps"]) for r in RunDirectory(run_dir).read_metrics()]
    assert len(steps) == len(set(steps)) and ("eval", 1500) in steps
