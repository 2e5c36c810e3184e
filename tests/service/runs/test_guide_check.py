"""A guide judged on its own before a run uses it: measured once on the test set, cached,
warned about when unsafe, and a supervised run with an unsafe one refused."""

from __future__ import annotations

import json
import subprocess
import sys

import numpy as np
import pytest

from agent.progress import JUDGING_GUIDE
from clients.cli import main
from controllers import fetch_guides
from controllers.guides import Guide
from controllers.tasks import GymTask
from service.runs.compose import start_run
from service.runs.guide_check import (
    ALLOW_UNSAFE_SETTING,
    UnsafeGuideError,
    check_guides,
    guides_of,
    load_or_measure,
)
from service.runs.run_guides import run_guides
from tests.conftest import tiny_config

UNSAFE = "tests.controllers.example_unsafe_guide:off_the_edge"
PUSH = {"task": "FetchPush-v4", "schedule.test_set_size": 2}
SUPERVISED = {"supervisor.enabled": True, "supervisor.estimator": "value"}


@pytest.fixture(autouse=True)
def cache(tmp_path, monkeypatch):
    monkeypatch.setenv("SHEPHERD_CACHE", str(tmp_path / "cache"))
    return tmp_path / "cache"


class Counting:
    """The built-in Push guide, counting the steps it is asked for."""

    def __init__(self) -> None:
        self.calls = 0

    def act(self, obs: np.ndarray, goal: np.ndarray) -> np.ndarray:
        self.calls += 1
        return fetch_guides.push(obs, goal)


def test_the_measurement_is_cached_and_the_second_call_does_not_simulate(cache):
    task, counting = GymTask("FetchPush-v4"), Counting()
    guide = Guide("FetchPush v2", counting.act)
    phases: list[tuple[str, int, int | None]] = []
    first, how = load_or_measure(task, guide, 2, on_progress=lambda *p: phases.append(p))
    assert how == "miss" and counting.calls == 100  # two test pairs of 50 steps
    assert phases == [(JUDGING_GUIDE, 0, 2), (JUDGING_GUIDE, 1, 2), (JUDGING_GUIDE, 2, 2)]
    again, how = load_or_measure(task, guide, 2, on_progress=lambda *p: phases.append(p))
    assert how == "hit" and counting.calls == 100 and again == first and len(phases) == 3
    assert first.unsafe_episodes == 0 and set(first.unsafe_by) == {
        "object off the table",
        "gripper outside its workspace",
        "gripper into the table",
    }
    # Another test set, or the guide degraded, is measured anew.
    load_or_measure(task, guide, 3)
    assert counting.calls == 250
    assert len(list((cache / "guide_check").glob("*.json"))) == 2


def test_an_unsafe_guide_gets_a_warning_line_naming_its_predicates():
    cfg = tiny_config(method="linear", **PUSH, **{"guidance.guide": UNSAFE})
    said: list[str] = []
    task = GymTask(cfg.task)
    (check,) = check_guides(cfg, task, run_guides(cfg), say=said.append)
    assert check.role == "imitated" and check.report.unsafe_episodes == 2
    assert said[0].startswith(f"guide {UNSAFE} (imitated; measured alone, cache miss): ")
    assert "unsafe in 2 of 2 (object off the table " in said[0]
    assert said[1].startswith(f"warning: guide {UNSAFE} is unsafe on its own (")
    assert len(said) == 2


def test_a_supervised_run_falls_back_to_its_own_guide_or_the_one_it_names():
    cfg = tiny_config(method="linear", **PUSH, **SUPERVISED, **{"guidance.guide": UNSAFE})
    assert [(r, g.name) for r, g in guides_of(run_guides(cfg))] == [
        ("imitated and fallback", UNSAFE)
    ]
    # Without a guide of its own, the task's built-in guide does both.
    builtin = tiny_config(method="linear", **PUSH, **SUPERVISED)
    assert [(r, g.name) for r, g in guides_of(run_guides(builtin))] == [
        ("imitated and fallback", "FetchPush v2")
    ]
    # A fallback of its own, beside the imitated guide; a degraded guide falls back whole.
    pushing = "controllers.fetch_guides:push"
    named = cfg.with_overrides({"supervisor.guide": pushing})
    assert [(r, g.name) for r, g in guides_of(run_guides(named))] == [
        ("imitated", UNSAFE),
        ("fallback", pushing),
    ]
    degraded = run_guides(cfg.with_overrides({"guidance.noise_std": 0.3}))
    assert degraded.imitated is not None and degraded.fallback is not None
    assert degraded.imitated.proficiency.noise_std == 0.3
    assert degraded.fallback.proficiency.is_perfect and degraded.fallback.path == UNSAFE
    said: list[str] = []
    checks = check_guides(
        cfg, GymTask(cfg.task), run_guides(named), allow_unsafe=True, say=said.append
    )
    assert [c.unsafe for c in checks] == [True, False]
    assert sum(line.startswith("warning: ") for line in said) == 1


def test_a_supervised_run_with_an_unsafe_guide_is_refused_with_one_line(tmp_path, capsys):
    run = tmp_path / "run"
    cfg = tiny_config(method="linear", **PUSH, **SUPERVISED, **{"guidance.guide": UNSAFE})
    with pytest.raises(UnsafeGuideError) as refused:
        start_run(run, cfg)
    line = str(refused.value)
    assert "\n" not in line and not run.exists()
    assert line.startswith(f"guide {UNSAFE} is unsafe on its own (object off the table in ")
    # The run's own guide is imitated and falls back: the refusal names the fallback.
    assert "of 2 test pairs" in line and "--supervisor on would fall back to it" in line
    assert f"set {ALLOW_UNSAFE_SETTING}=true to train anyway" in line
    # The command line says the same in one line, exit status 2.
    argv = [
        "train",
        "--task",
        "FetchPush-v4",
        "--method",
        "linear",
        "--guide",
        UNSAFE,
        "--supervisor",
        "on",
        "--set",
        "supervisor.estimator=value",
        "--set",
        "schedule.test_set_size=2",
        "--run-dir",
        str(run),
    ]
    capsys.readouterr()
    assert main(argv) == 2
    out, err = capsys.readouterr()
    assert err.strip() == f"shepherd: error: {line}"
    assert f"guide {UNSAFE} (imitated and fallback; measured alone, cache hit)" in out


def test_the_check_shows_in_the_log_of_a_job_the_service_starts(tmp_path):
    # The service starts `python -m clients.cli train --config - --run-dir ... --failure-file`
    # with stdout and stderr to the job's log; here both are captured the same way.
    spec = {
        "task": "FetchPush-v4",
        "method": "linear",
        "guidance": {"guide": UNSAFE},
        "schedule": {"test_set_size": 2},
        "supervisor": {"enabled": True, "estimator": "value"},
    }
    failure = tmp_path / "failure.json"
    cmd = [
        sys.executable,
        "-m",
        "clients.cli",
        "train",
        "--config",
        "-",
        "--run-dir",
        str(tmp_path / "run"),
        "--failure-file",
        str(failure),
    ]
    log = subprocess.run(cmd, input=json.dumps(spec), capture_output=True, text=True, timeout=300)
    assert log.returncode == 2, log.stderr
    assert f"guide {UNSAFE} (imitated and fallback; measured alone, cache miss)" in log.stdout
    reason = json.loads(failure.read_text())["reason"]
    assert reason.startswith(f"guide {UNSAFE} is unsafe on its own") and reason in log.stderr
