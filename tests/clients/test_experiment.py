"""`shepherd experiment`: a real grid of real runs in child processes, its figures, its resume."""

import csv
import json
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

from agent.run_dir import RunDirectory, RunDirError
from clients.cli import main

TINY = [
    "--set",
    "td3.hidden=[32,32]",
    "--set",
    "schedule.train_every=100",
    "--set",
    "schedule.gradient_steps=10",
    "--set",
    "schedule.learning_starts=100",
    "--set",
    "schedule.test_set_size=2",
    "--set",
    "replay.capacity=5000",
    "--set",
    "schedule.checkpoint_every=100",
    "--set",
    "guidance.qg_collect_steps=100",
    "--set",
    "guidance.qg_gradient_steps=10",
    "--no-progress",
]


@pytest.fixture(autouse=True)
def private_cache(tmp_path, monkeypatch):
    monkeypatch.setenv("SHEPHERD_CACHE", str(tmp_path / "cache"))


def grid(out, *extra, steps=200, methods="none,linear,qfilter,qfilter-nobc", seeds="0,1"):
    argv = ["experiment", "--tasks", "FetchReach-v4", "--methods", methods, "--seeds", seeds]
    return main(
        [*argv, "--steps", str(steps), "--eval-every", "100", "--out", str(out), *TINY, *extra]
    )


def rows(path):
    with open(path) as f:
        return list(csv.DictReader(f))


def env_steps(run_dir):
    return [(r["kind"], r["env_steps"]) for r in RunDirectory(run_dir).read_metrics()]


def test_grid_runs_every_cell_and_draws_figures_1_and_2(tmp_path, capsys):
    out = tmp_path / "grid"
    assert grid(out) == 0
    runs = out / "runs" / "FetchReach-v4"
    for variant in ("none", "linear", "qfilter", "qfilter-nobc"):
        for seed in (0, 1):
            cfg = RunDirectory.open(runs / variant / f"seed{seed}").load_config()
            assert (cfg.seed, cfg.steps, cfg.td3.hidden) == (seed, 200, (32, 32))
            assert (runs / variant / f"seed{seed}.log").exists()
    assert (
        RunDirectory.open(runs / "qfilter-nobc" / "seed0").load_config().guidance.bc_term is False
    )
    fig1 = rows(out / "figures" / "figure1.csv")
    assert {(r["variant"], r["metric"]) for r in fig1} >= {
        ("none", "success_rate"),
        ("linear", "bc_loss"),
        ("qfilter", "qfilter_fraction"),
    }
    assert all(r["seeds"] == "0 1" for r in fig1)
    assert not any(r["variant"] == "none" and r["metric"] == "bc_loss" for r in fig1)
    linear_fraction = [
        float(r["mean"])
        for r in fig1
        if (r["variant"], r["metric"]) == ("linear", "qfilter_fraction")
    ]
    assert linear_fraction and all(f == 1.0 for f in linear_fraction)  # linear always imitates
    fig2 = rows(out / "figures" / "figure2.csv")
    assert {r["variant"] for r in fig2} == {"qfilter", "qfilter-nobc", "none"}  # none: the floor
    for name in ("figure1.png", "figure2.png"):
        assert (out / "figures" / name).stat().st_size > 5000
    spec = json.loads((out / "experiment.json").read_text())
    assert (
        spec["variants"] == ["none", "linear", "qfilter", "qfilter-nobc"] and spec["steps"] == 200
    )
    tables = (out / "figures" / "seeds.md").read_text()
    assert tables.startswith("## FetchReach-v4") and "| qfilter-nobc | 1 | " in tables
    printed = capsys.readouterr().out
    assert "FetchReach-v4 qfilter: 2 seed(s), success" in printed
    assert f"per-seed tables: {out / 'figures' / 'seeds.md'}" in printed


def test_rerun_skips_complete_cells_and_resumes_a_larger_budget(tmp_path, capsys):
    out = tmp_path / "grid"
    assert grid(out, methods="none", seeds="0") == 0
    run = out / "runs" / "FetchReach-v4" / "none" / "seed0"
    before = env_steps(run)
    assert grid(out, methods="none", seeds="0") == 0
    assert "1 of 1 runs already complete" in capsys.readouterr().out
    assert env_steps(run) == before  # nothing trained twice
    assert grid(out, methods="none,linear", seeds="0", steps=300) == 0
    after = env_steps(run)
    assert after[: len(before)] == before
    assert [s for k, s in after if k == "train"] == [100, 200, 300]  # continued, not restarted
    assert RunDirectory.open(run).load_config().steps == 300
    assert env_steps(out / "runs" / "FetchReach-v4" / "linear" / "seed0")[-1] == ("eval", 300)


def grid_process_with_a_checkpoint(out: Path) -> tuple[subprocess.Popen[str], Path]:
    """A real `shepherd experiment` process of one long cell, once the cell has checkpointed."""
    argv = [
        "experiment",
        "--tasks",
        "FetchReach-v4",
        "--methods",
        "none",
        "--seeds",
        "0",
        "--steps",
        "100000",
        "--eval-every",
        "100000",
        "--out",
        str(out),
        *TINY,
    ]
    proc = subprocess.Popen(
        [sys.executable, "-m", "clients.cli", *argv], stderr=subprocess.PIPE, text=True
    )
    run = out / "runs" / "FetchReach-v4" / "none" / "seed0"
    deadline = time.monotonic() + 300
    while not (run / "checkpoint.pt").exists():
        if time.monotonic() > deadline or proc.poll() is not None:
            proc.kill()
            pytest.fail(f"no checkpoint: {proc.communicate()[1]}")
        time.sleep(0.05)
    return proc, run


def test_sigterm_stops_the_grid_and_its_runs_with_their_checkpoints(tmp_path):
    """`kill PID` of `shepherd experiment`: its children must not train on without it."""
    proc, run = grid_process_with_a_checkpoint(tmp_path / "grid")
    try:
        proc.send_signal(signal.SIGTERM)
        _, err = proc.communicate(timeout=90)
    finally:
        proc.kill()
    assert proc.returncode == 130, err
    stopped = RunDirectory.open(run)
    stopped.hold()  # refused if the run's process still trained
    stopped.release()
    assert 0 < stopped.load_checkpoint()["counters"]["env_steps"] < 100000


def test_a_grid_killed_outright_takes_its_runs_with_it(tmp_path):
    """`kill -9 PID` of `shepherd experiment` runs no handler: the kernel must end its cells."""
    proc, run = grid_process_with_a_checkpoint(tmp_path / "grid")
    proc.kill()
    proc.communicate(timeout=30)
    held = RunDirectory.open(run)
    deadline = time.monotonic() + 30  # the child's end and its lock's release are prompt
    while True:
        try:
            held.hold()  # refused while the orphaned cell trained on
            break
        except RunDirError:
            assert time.monotonic() < deadline, "the cell trains on without its grid"
            time.sleep(0.1)
    held.release()


def test_a_stored_cell_with_other_settings_is_refused_untouched(tmp_path, capsys):
    out = tmp_path / "grid"
    assert grid(out, methods="none", seeds="0") == 0
    metrics = (out / "runs" / "FetchReach-v4" / "none" / "seed0" / "metrics.jsonl").read_bytes()
    capsys.readouterr()
    assert grid(out, "--set", "td3.gamma=0.9", methods="none", seeds="0") == 2
    err = capsys.readouterr().err
    assert "td3.gamma=0.9 (the run has 0.98)" in err and len(err.strip().splitlines()) == 1
    assert (
        out / "runs" / "FetchReach-v4" / "none" / "seed0" / "metrics.jsonl"
    ).read_bytes() == metrics


def test_proficiency_sweep_reports_success_and_filter_fraction_per_level(tmp_path, capsys):
    out = tmp_path / "sweep"
    assert grid(out, "--sweep", "guidance.noise_std=0,0.5", methods="naive", seeds="0") == 0
    assert (out / "runs" / "FetchReach-v4" / "naive" / "guidance.noise_std=0.5" / "seed0").is_dir()
    table = rows(out / "figures" / "sweep.csv")
    assert [r["guidance.noise_std"] for r in table] == ["0", "0.5"]
    assert all(r["filter_fraction_mean"] and r["guide_success"] for r in table)
    assert float(table[0]["guide_success"]) == 1.0  # the Reach guide at full proficiency
    assert (out / "figures" / "sweep.png").stat().st_size > 5000
    assert "naive guidance.noise_std=0.5 (guide" in capsys.readouterr().out


@pytest.mark.parametrize(
    ("argv", "message"),
    [
        (["--methods", "qfiltr"], "unknown variant(s) qfiltr; choose from none, linear"),
        (["--seeds", "a,b"], "--seeds must be integers"),
        (["--tasks", "FetchPsh-v4"], "did you mean FetchPush-v4"),
        (["--sweep", "guidance.noise_std"], "--sweep expects KEY=V1,V2"),
        (["--sweep", "guidance.nois=0,1"], "unknown setting 'guidance.nois'"),
        (["--methods", "none,none"], "lists a value twice"),
    ],
)
def test_bad_grid_is_one_line_and_nothing_runs(tmp_path, argv, message, capsys):
    flags = {"--tasks": "FetchReach-v4", "--methods": "none", "--seeds": "0"}
    flags.update(zip(argv[::2], argv[1::2], strict=True))
    out = tmp_path / "grid"
    argv = ["experiment", *(x for kv in flags.items() for x in kv), "--steps", "100"]
    assert main([*argv, "--out", str(out), "--no-progress"]) == 2
    err = capsys.readouterr().err.strip()
    assert message in err and len(err.splitlines()) == 1
    assert not (out / "runs").exists()
