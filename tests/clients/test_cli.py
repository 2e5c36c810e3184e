"""The command line as a user meets it: real runs, real files, one-line errors."""

import os
import subprocess
import sys

import pytest

from agent.config import TrainConfig
from agent.run_dir import RunDirectory
from clients.cli import main
from clients.plotting import load_eval_curves

TINY = [
    "--steps",
    "200",
    "--eval-every",
    "100",
    "--no-progress",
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
]


def snapshot(path):
    return {p.name: p.read_bytes() for p in path.iterdir()}


def test_train_writes_run_and_plot(tmp_path, capsys):
    run = tmp_path / "run"
    assert main(["train", "--task", "FetchReach-v4", "--run-dir", str(run), *TINY]) == 0
    out = capsys.readouterr().out
    assert "test success rate at 200 env steps" in out
    assert (run / "success.png").stat().st_size > 1000
    assert RunDirectory.open(run).load_config().td3.hidden == (32, 32)


@pytest.mark.parametrize(
    ("argv", "message"),
    [
        (
            ["train", "--task", "FetchPsh-v4"],
            "unknown task 'FetchPsh-v4'; did you mean FetchPush-v4",
        ),
        (["train", "--task", "FetchReach-v4", "--set", "td3.gamma=1.5"], "td3.gamma"),
        (
            ["train", "--task", "FetchReach-v4", "--set", "td3.gama=0.9"],
            "unknown setting 'td3.gama'",
        ),
        (["train", "--task", "FetchReach-v4", "--set", "nonsense"], "KEY=VALUE"),
        (["train", "--method", "dagger"], "method"),
        (["train", "--resume", "/nonexistent/run"], "does not exist"),
        (["plot", "/nonexistent/run"], "does not exist"),
        (["guide", "eval", "--task", "Pendulum-v1"], "no built-in guide for 'Pendulum-v1'"),
        (["guide", "eval", "--task", "FetchPush-v4", "--guide", "x"], "package.module:name"),
        (["guide", "eval", "--task", "FetchPush-v4", "--noise", "-1"], "noise_std must be >= 0"),
    ],
)
def test_bad_input_is_one_line_and_exit_2(argv, message, capsys):
    assert main(argv) == 2
    err = capsys.readouterr().err.strip()
    assert message in err
    assert len(err.splitlines()) == 1 and err.startswith("shepherd: error:")


def test_bad_resume_leaves_the_run_directory_untouched(tmp_path, capsys):
    run = tmp_path / "run"
    assert main(["train", "--task", "FetchReach-v4", "--run-dir", str(run), *TINY]) == 0
    before = snapshot(run)
    assert main(["train", "--resume", str(run), "--seed", "9"]) == 2
    assert main(["train", "--task", "FetchReach-v4", "--run-dir", str(run)]) == 2
    assert main(["train", "--resume", str(run), "--set", "td3.gamma=0.5"]) == 2
    assert "disagrees with the stored run" in capsys.readouterr().err
    assert snapshot(run) == before


def test_foreign_directory_is_refused_and_kept(tmp_path, capsys):
    (tmp_path / "thesis.tex").write_text("precious")
    assert main(["train", "--task", "FetchReach-v4", "--run-dir", str(tmp_path), *TINY]) == 2
    assert main(["train", "--resume", str(tmp_path)]) == 2
    assert main(["plot", str(tmp_path)]) == 2
    assert snapshot(tmp_path) == {"thesis.tex": b"precious"}


def fake_run(root, name, method, seed, points):
    """A run directory as the trainer writes it, with chosen evaluation results."""
    cfg = TrainConfig.build({"task": "FetchPush-v4", "seed": seed, "method": method})
    run = RunDirectory.create(root / name, cfg)
    for steps, success in points:
        run.append_metrics({"kind": "train", "env_steps": steps, "critic_loss": 0.1})
        run.append_metrics({"kind": "eval", "env_steps": steps, "success_rate": success})
    return root / name


def test_plot_aggregates_seeds_of_a_method_as_mean_and_std(tmp_path, capsys):
    dirs = [
        fake_run(tmp_path, "s0", "none", 0, [(20000, 0.2), (40000, 0.4)]),
        fake_run(tmp_path, "s1", "none", 1, [(20000, 0.4), (40000, 0.8), (60000, 0.9)]),
    ]
    (curve,) = load_eval_curves(dirs)
    assert curve.seeds == (0, 1)
    assert list(curve.env_steps) == [20000, 40000]  # the steps both seeds reached
    assert list(curve.mean) == pytest.approx([0.3, 0.6])
    assert list(curve.std) == pytest.approx([0.1, 0.2])
    out = tmp_path / "push.png"
    assert main(["plot", *map(str, dirs), "-o", str(out)]) == 0
    assert out.stat().st_size > 1000
    assert "final success 0.60 +- 0.20" in capsys.readouterr().out


def test_console_script_runs_as_a_process(tmp_path):
    result = subprocess.run(
        [sys.executable, "-m", "clients.cli", "train", "--task", "NoSuchTask-v0"],
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert result.returncode == 2
    assert result.stderr.strip() == "shepherd: error: unknown task 'NoSuchTask-v0'"
    assert "Traceback" not in result.stderr


def test_short_fetch_reach_run_learns(tmp_path):
    """End to end at the paper's settings: FetchReach reaches a high test success rate."""
    run = tmp_path / "reach"
    argv = [
        "train",
        "--task",
        "FetchReach-v4",
        "--steps",
        "4000",
        "--eval-every",
        "4000",
        "--run-dir",
        str(run),
        "--no-progress",
        "--set",
        "schedule.test_set_size=50",
    ]
    assert main(argv) == 0
    rows = RunDirectory.open(run).read_metrics()
    final = [r for r in rows if r["kind"] == "eval"][-1]
    assert final["env_steps"] == 4000
    assert final["success_rate"] >= 0.9


def test_sigkilled_run_resumes_to_the_same_metrics(tmp_path):
    """A real kill -9 of `shepherd train`; `--resume` then matches an uninterrupted run."""
    import os
    import signal
    import time

    args = [
        "--task",
        "FetchReach-v4",
        "--steps",
        "600",
        "--eval-every",
        "200",
        *TINY[4:],
        "--set",
        "schedule.checkpoint_every=200",
        "--set",
        "schedule.gradient_steps=100",
    ]
    base = [sys.executable, "-m", "clients.cli", "train"]
    subprocess.run([*base, *args, "--run-dir", str(tmp_path / "full")], check=True, timeout=300)

    killed = tmp_path / "killed"
    proc = subprocess.Popen([*base, *args, "--run-dir", str(killed)])
    deadline = time.monotonic() + 300
    # Wait until past the first checkpoint (a row beyond 200 steps), then kill -9.
    while time.monotonic() < deadline:
        rows = RunDirectory.open(killed).read_metrics() if (killed / "config.json").exists() else []
        if (killed / "checkpoint.pt").exists() and any(r["env_steps"] > 200 for r in rows):
            break
        time.sleep(0.01)
    os.kill(proc.pid, signal.SIGKILL)
    proc.wait(timeout=30)
    assert proc.returncode == -signal.SIGKILL
    assert RunDirectory.open(killed).read_metrics()[-1]["env_steps"] < 600

    subprocess.run([*base, "--resume", str(killed), "--no-progress"], check=True, timeout=300)
    assert learning(killed) == learning(tmp_path / "full")


def test_a_compiled_run_repeats_its_metrics_in_another_process(tmp_path):
    """The compiled update's rounding is not eager's, but it is its own every time: the
    same seeded run, in two processes (the second compiles from inductor's cache, which a
    compiled run keeps in ``$SHEPHERD_CACHE/inductor``)."""
    args = ["--task", "FetchReach-v4", *TINY, "--set", "td3_update=compiled"]
    env = {k: v for k, v in os.environ.items() if k != "TORCHINDUCTOR_CACHE_DIR"}
    env["SHEPHERD_CACHE"] = str(tmp_path / "cache")
    for name in ("first", "second"):
        subprocess.run(
            [
                sys.executable,
                "-m",
                "clients.cli",
                "train",
                *args,
                "--run-dir",
                str(tmp_path / name),
            ],
            check=True,
            timeout=600,
            env=env,
        )
        assert any((tmp_path / "cache" / "inductor").rglob("*.so")), "no compiled graphs kept"
    first = learning(tmp_path / "first")
    assert any("critic_loss" in r for r in first)  # it trained
    assert RunDirectory.open(tmp_path / "first").load_config().td3_update == "compiled"
    assert learning(tmp_path / "second") == first


def learning(path):
    """A run's metrics without its timings: what a rerun must repeat."""
    timing = {"wall_time", "steps_per_second", "train_seconds"}
    rows = RunDirectory.open(path).read_metrics()
    return [{k: v for k, v in r.items() if k not in timing} for r in rows]


def test_sigint_stops_a_run_started_with_sigint_ignored(tmp_path, capsys):
    """`cmd &` in a script starts the process with SIGINT ignored; the service and the
    grid still stop its runs with SIGINT, and the run must end with its checkpoint.
    While it trains, a resume of the same run from another process is refused."""
    import signal
    import time

    run = tmp_path / "bg"
    proc = subprocess.Popen(
        [
            sys.executable,
            "-m",
            "clients.cli",
            "train",
            "--task",
            "FetchReach-v4",
            "--steps",
            "100000",
            *TINY[4:],
            "--set",
            "schedule.checkpoint_every=200",
            "--run-dir",
            str(run),
        ],
        preexec_fn=lambda: signal.signal(signal.SIGINT, signal.SIG_IGN),
        stderr=subprocess.PIPE,
        text=True,
    )
    try:
        deadline = time.monotonic() + 300
        while not (run / "checkpoint.pt").exists():
            assert time.monotonic() < deadline and proc.poll() is None, "no checkpoint"
            time.sleep(0.05)
        config = (run / "config.json").read_bytes()
        assert main(["train", "--resume", str(run), "--steps", "200000", "--no-progress"]) == 2
        refused = capsys.readouterr().err
        assert f"'{run}' is being trained by another process" in refused
        assert (run / "config.json").read_bytes() == config  # the new budget was not stored
        assert proc.poll() is None  # the run trains on
        proc.send_signal(signal.SIGINT)
        _, err = proc.communicate(timeout=60)
    finally:
        proc.kill()
    assert proc.returncode == 130, err
    assert "interrupted; continue with 'shepherd train --resume RUN_DIR'" in err
    assert 0 < RunDirectory.open(run).load_checkpoint()["counters"]["env_steps"] < 100000


def test_guide_eval_prints_the_success_rate(capsys):
    assert main(["guide", "eval", "--task", "FetchPickAndPlace-v4", "--episodes", "5"]) == 0
    out = capsys.readouterr().out
    assert (
        "FetchPickAndPlace-v4, guide FetchPickAndPlace v3: success rate 1.00 on 5 test pairs" in out
    )
    none = "object off the table 0, gripper outside its workspace 0, gripper into the table 0"
    assert f"unsafe in 0 of 5 ({none})" in out


def test_guide_eval_prints_the_unsafe_episodes_of_the_guide_per_predicate(capsys):
    assert main(["guide", "eval", "--task", "FetchPush-v4", "--episodes", "10"]) == 0
    out = capsys.readouterr().out
    assert "success rate 0.90 on 10 test pairs" in out
    # The built-in Push guide keeps the block on the table: a safe fallback.
    per = "object off the table 0, gripper outside its workspace 0, gripper into the table 0"
    assert f"unsafe in 0 of 10 ({per})" in out


def test_guided_train_with_a_bad_guide_writes_nothing(tmp_path, capsys):
    run = tmp_path / "run"
    argv = [
        "train",
        "--task",
        "FetchPush-v4",
        "--method",
        "naive",
        "--guide",
        "nope:fn",
        "--run-dir",
        str(run),
    ]
    assert main(argv) == 2
    assert "cannot import guide module 'nope'" in capsys.readouterr().err
    assert not run.exists()


def test_guided_train_logs_the_bc_metrics(tmp_path):
    run = tmp_path / "run"
    assert (
        main(
            [
                "train",
                "--task",
                "FetchPickAndPlace-v4",
                "--method",
                "linear",
                "--run-dir",
                str(run),
                *TINY,
            ]
        )
        == 0
    )
    rows = [r for r in RunDirectory.open(run).read_metrics() if r["kind"] == "train"]
    trained = [r for r in rows if r["gradient_steps"] > 0]
    assert trained and all(r["qfilter_fraction"] == 1.0 for r in trained)
    assert all(
        r["bc_weight"] == pytest.approx(2.0 * (1 - r["env_steps"] / 500_000)) for r in trained
    )
    assert all(r["bc_loss"] > 0.0 for r in trained)
