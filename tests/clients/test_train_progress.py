"""``shepherd train`` shows a bar for each long step before training (the supervisor's RoA
calibration, Q^G's rollouts, fit and measurement), ``--no-progress`` silences them, a
launcher's ``--progress-file`` gets each phase, and none of it changes a number."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from agent.progress import FITTING_QG, GUIDE_ROLLOUTS, MEASURING_QG, ROA_CALIBRATION, ROA_FIT
from clients.cli import main
from service.progress import read_phase

SMALL_QG = ["--set", "guidance.qg_collect_steps=500", "--set", "guidance.qg_gradient_steps=60"]
FAST_ROA = [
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
    "--set",
    "schedule.test_set_size=3",
    "--set",
    "td3.hidden=[16]",
    "--set",
    "td3.batch_size=16",
    "--set",
    "schedule.gradient_steps=5",
]
PHASES = (ROA_CALIBRATION, ROA_FIT, GUIDE_ROLLOUTS, FITTING_QG, MEASURING_QG)


def _train(run: Path, *extra: str) -> int:
    argv = ["train", "--task", "CartPoleGoal-v0", "--method", "qfilter", "--supervisor", "on"]
    return main([*argv, *SMALL_QG, *FAST_ROA, *TINY, "--run-dir", str(run), *extra])


def _numbers(run: Path) -> list[dict]:
    """The run's metrics without its timings."""
    rows = [json.loads(line) for line in (run / "metrics.jsonl").read_text().splitlines()]
    timing = ("wall_time", "steps_per_second", "seconds")
    return [{k: v for k, v in r.items() if not any(t in k for t in timing)} for r in rows]


def test_each_long_step_shows_a_bar_and_no_progress_silences_them(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch, capsys
) -> None:
    monkeypatch.setenv("SHEPHERD_CACHE", str(tmp_path / "cache-a"))
    assert _train(tmp_path / "shown") == 0
    err = capsys.readouterr().err.replace("\r", "\n")
    finals = {
        p: [line for line in err.splitlines() if line.startswith(f"{p}: 100%")] for p in PHASES
    }
    assert all(finals.values()), {p: bool(v) for p, v in finals.items()}
    # Count, total and rate in each phase's own unit, as tqdm prints them.
    assert "| 500/500 [" in finals[GUIDE_ROLLOUTS][-1] and "step/s" in finals[GUIDE_ROLLOUTS][-1]
    assert "| 60/60 [" in finals[FITTING_QG][-1] and "grad step/s" in finals[FITTING_QG][-1]
    # The test pairs, run to the task's limit and past it to Q^G's horizon.
    assert "| 6/6 [" in finals[MEASURING_QG][-1]
    assert "env steps: 100%" in err

    # Silenced, with a fresh cache so that every fit runs again; the launcher's file
    # still hears of each phase.
    monkeypatch.setenv("SHEPHERD_CACHE", str(tmp_path / "cache-b"))
    progress = tmp_path / "job.progress.json"
    assert _train(tmp_path / "quiet", "--no-progress", "--progress-file", str(progress)) == 0
    err = capsys.readouterr().err
    assert not any(p in err for p in (*PHASES, "env steps"))
    phase = read_phase(progress)
    assert phase is not None and (phase.phase, phase.done, phase.total) == ("training", 200, 200)
    assert _numbers(tmp_path / "quiet") == _numbers(tmp_path / "shown")
