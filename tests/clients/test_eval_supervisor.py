"""``shepherd eval`` with the run's own supervisor on and off: a real supervised
CartPoleGoal run (the model-based estimate, fitted small), its stored estimate reused."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from agent.run_dir import RunDirectory
from clients.cli import main

FAST_ESTIMATE = [
    "--set",
    "supervisor.starts=4",
    "--set",
    "supervisor.check_samples=30",
    "--set",
    "supervisor.conservatism_samples=30",
]
TINY = [
    "--steps",
    "200",
    "--eval-every",
    "200",
    "--no-progress",
    "--set",
    "schedule.test_set_size=4",
    "--set",
    "td3.hidden=[16]",
    "--set",
    "schedule.gradient_steps=5",
]


def test_eval_with_and_without_the_runs_supervisor(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch, capsys
) -> None:
    monkeypatch.setenv("SHEPHERD_CACHE", str(tmp_path / "cache"))
    run = tmp_path / "run"
    argv = ["train", "--task", "CartPoleGoal-v0", "--supervisor", "on", *TINY, *FAST_ESTIMATE]
    assert main([*argv, "--run-dir", str(run)]) == 0
    capsys.readouterr()
    last = [r for r in RunDirectory.open(run).read_metrics() if r["kind"] == "eval"][-1]
    # An emptied cache shows that eval reads the estimate the run keeps, fitting nothing.
    for cached in (tmp_path / "cache").rglob("*"):
        if cached.is_file():
            cached.unlink()

    reports = {}
    for mode in ("on", "off"):
        assert main(["eval", str(run), "--supervisor", mode, "--json"]) == 0
        reports[mode] = json.loads(capsys.readouterr().out)
    on, off = reports["on"], reports["off"]
    assert on["supervisor"] is True and off["supervisor"] is False
    # Supervised as its evaluations were (in_evaluation), it scores as they did.
    assert on["success_rate"] == last["success_rate"]
    assert on["takeover_fraction"] == pytest.approx(last["takeover_fraction"])
    assert on["unsafe_episodes"] == last["safety_violations"]
    assert on["takeover_fraction"] > 0 and off["takeover_fraction"] == 0
    assert not any((tmp_path / "cache").rglob("*.json"))

    assert main(["eval", str(run)]) == 0  # the run's own setting: supervised
    printed = capsys.readouterr().out
    assert "supervisor on: takeover fraction" in printed and "on 4 test pairs" in printed
