"""The supervisor's command lines: the RoA estimate and its plot, and refusals in one line."""

from __future__ import annotations

from pathlib import Path

import pytest

from clients.cli import main

SMALL_ESTIMATE = [
    *("--set", "supervisor.starts=4"),
    *("--set", "supervisor.check_samples=30"),
    *("--set", "supervisor.conservatism_samples=30"),
]
"""The RoA estimate of a supervised CartPoleGoal run, measured small: seconds, not a minute."""


@pytest.fixture(autouse=True)
def own_cache(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setenv("SHEPHERD_CACHE", str(tmp_path / "cache"))


def test_roa_estimate_reports_and_draws_the_slice(tmp_path: Path, capsys) -> None:
    out = tmp_path / "roa.png"
    argv = ["roa", "estimate", "--task", "CartPoleGoal-v0", "--starts", "4", "--samples", "30"]
    assert main([*argv, "-o", str(out)]) == 0
    printed = capsys.readouterr().out
    assert "RoA estimate (miss)" in printed and "conservatism" in printed
    # The looked-ahead estimate (the default lookahead, 100) is measured and cached too.
    assert "looked ahead 100 guide steps on the model (miss)" in printed
    assert out.stat().st_size > 10_000
    assert main([*argv, "-o", str(out)]) == 0
    printed = capsys.readouterr().out
    assert "RoA estimate (hit)" in printed  # cached like Q^G
    assert "looked ahead 100 guide steps on the model (hit)" in printed
    assert main([*argv, "--lookahead", "0", "-o", str(out)]) == 0
    assert "looked ahead" not in capsys.readouterr().out


@pytest.mark.parametrize(
    ("argv", "message"),
    [
        (["roa", "estimate", "--task", "FetchReach-v4"], "no symbolic model"),
        (
            ["roa", "estimate", "--task", "CartPoleGoal-v0", "--starts", "0"],
            "--starts must be at least 1",
        ),
        (
            ["roa", "estimate", "--task", "CartPoleGoal-v0", "--lookahead", "-3"],
            "--lookahead must be 0 or more",
        ),
        (
            [
                "train",
                "--task",
                "FetchReach-v4",
                "--supervisor",
                "on",
                "--set",
                "supervisor.estimator=model",
                "--run-dir",
                "RUN",
            ],
            "no symbolic model",
        ),
        (
            [
                "train",
                "--task",
                "CartPoleGoal-v0",
                "--supervisor",
                "on",
                "--set",
                "supervisor.release_margin=0.1",
                *SMALL_ESTIMATE,  # the estimate the margins are checked against
                "--run-dir",
                "RUN",
            ],
            "supervisor.release_margin",
        ),
    ],
)
def test_bad_supervisor_input_ends_in_one_line(tmp_path: Path, capsys, argv, message) -> None:
    argv = [str(tmp_path / "run") if a == "RUN" else a for a in argv]
    assert main(argv) == 2
    err = capsys.readouterr().err.strip()
    # One line of error, after the progress bars of whatever ran before it (an estimate
    # the margins are checked against), and no traceback.
    last = err.splitlines()[-1]
    assert last.startswith("shepherd: error: ") and message in last and "Traceback" not in err
    assert not (tmp_path / "run").exists()


def test_plot_safety_compares_runs_with_the_supervisor_on_and_off(tmp_path: Path, capsys) -> None:
    tiny = [
        "--steps",
        "200",
        "--eval-every",
        "200",
        "--set",
        "schedule.test_set_size=2",
        "--set",
        "td3.hidden=[16]",
        "--set",
        "schedule.gradient_steps=5",
        "--no-progress",
    ]
    runs = []
    for mode in ("off", "on"):
        run = tmp_path / mode
        assert (
            main(
                [
                    "train",
                    "--task",
                    "CartPoleGoal-v0",
                    "--supervisor",
                    mode,
                    *tiny,
                    *SMALL_ESTIMATE,
                    "--run-dir",
                    str(run),
                ]
            )
            == 0
        )
        assert (run / "safety.png").stat().st_size > 10_000
        runs.append(str(run))
    printed = capsys.readouterr().out
    assert "RoA estimate (miss)" in printed and "unsafe training episodes" in printed
    out = tmp_path / "both.png"
    assert main(["plot", "--safety", *runs, "-o", str(out)]) == 0
    assert out.stat().st_size > 10_000
