"""Training with the risk critic on FetchPush: real MuJoCo, a real fit, a tiny learner."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import numpy as np
import pytest
import torch

from clients.cli import main
from service.runs.compose import start_run
from supervisor.estimators import roa_report
from supervisor.estimators.risk import RISK_DATA_FILE, RISK_FILE, RiskReport
from supervisor.risk_critic import RiskEstimate
from tests.conftest import SMALL_RISK_FIT, tiny_config

TASK = "FetchPush-v4"


@pytest.fixture(autouse=True)
def own_cache(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setenv("SHEPHERD_CACHE", str(tmp_path / "cache"))


def rows(run: Path, kind: str) -> list[dict]:
    lines = (run / "metrics.jsonl").read_text().splitlines()
    return [r for r in map(json.loads, lines) if r["kind"] == kind]


def train(run: Path, steps: int, **settings) -> RiskEstimate | None:
    """A new run; the risk estimate it trained with (None: unsupervised)."""
    trainer, _ = start_run(run, tiny_config(task=TASK, steps=steps, **settings))
    try:
        trainer.train()
    finally:
        trainer.close()
    online = trainer.online
    return online if isinstance(online, RiskEstimate) else None


def test_a_risk_supervised_run_updates_its_critic_online_and_resumes_from_its_own_copy(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    run = tmp_path / "run"
    estimate = train(run, 200, **SMALL_RISK_FIT)
    assert estimate is not None
    report = roa_report(json.loads((run / "roa.json").read_text()))
    assert isinstance(report, RiskReport) and report.cache == "miss"
    assert report.threshold.eps == estimate.eps and report.fit_steps >= 1000
    assert report.held_out_unsafe_episodes > 0 and report.threshold.pairs > 0
    assert (run / RISK_FILE).exists() and (run / RISK_DATA_FILE).exists()
    train_rows = rows(run, "train")
    assert all({"risk_loss", "risk_mean", "risk_buffer_costs"} <= set(r) for r in train_rows)
    state = torch.load(run / "checkpoint.pt", weights_only=True)
    # The checkpoint holds the critic as updated online, not as first fitted.
    online = state["online"]["learner"]["critic"]["weights.0"].numpy()
    first = dict(np.load(run / RISK_FILE))["w0"]
    np.testing.assert_allclose(online, estimate.net.weights[0], rtol=1e-6)
    assert np.abs(online - first).max() > 0
    # A resume reads the run's own estimate and checkpoint, never the cache, and the CLI
    # shows the estimate's report as it does the other estimates'.
    shutil.rmtree(tmp_path / "cache")
    capsys.readouterr()
    assert main(["train", "--resume", str(run), "--steps", "300", "--no-progress"]) == 0
    out = capsys.readouterr().out
    assert f"the guide takes over when Q_risk(s, a) > {report.threshold.eps:.3f}" in out
    assert not (tmp_path / "cache").exists()
    assert len(rows(run, "train")) == len(train_rows) + 1
    assert rows(run, "train")[-1]["risk_buffer_costs"] >= train_rows[-1]["risk_buffer_costs"]


TIMING = {"wall_time", "steps_per_second", "train_seconds", "risk_seconds"}


def learning_rows(run: Path) -> list[dict]:
    rows = [json.loads(line) for line in (run / "metrics.jsonl").read_text().splitlines()]
    return [{k: v for k, v in r.items() if k not in TIMING} for r in rows]


def test_a_risk_run_on_a_worker_equals_the_local_run(tmp_path: Path) -> None:
    """The online updates reach the worker with the rounds after them: every metric of a
    run on one worker equals the local run's (the critic's losses and risks included)."""
    settings = {
        **SMALL_RISK_FIT,
        "schedule.train_every": 100,
        "schedule.learning_starts": 100,
        "schedule.gradient_steps": 20,
        "schedule.test_set_size": 3,
        "td3.hidden": "[16]",
        "td3.batch_size": 32,
    }
    argv = [
        "train",
        "--task",
        TASK,
        "--supervisor",
        "on",
        "--steps",
        "300",
        "--eval-every",
        "300",
        "--no-progress",
    ]
    for key, value in settings.items():
        if key != "supervisor.enabled":
            text = json.dumps(value) if isinstance(value, list) else str(value)
            argv += ["--set", f"{key}={text}"]
    assert main([*argv, "--run-dir", str(tmp_path / "local")]) == 0
    assert main([*argv, "--workers", "1", "--run-dir", str(tmp_path / "remote")]) == 0
    local, remote = learning_rows(tmp_path / "local"), learning_rows(tmp_path / "remote")
    assert remote == local
    train_rows = [r for r in local if r["kind"] == "train"]
    assert len(train_rows) == 3 and all("risk_loss" in r for r in train_rows)
    # The critic did change between rounds: its mean risk is not the same each round.
    assert len({r["risk_mean"] for r in train_rows}) == 3


@pytest.mark.slow
def test_a_short_risk_supervised_fetch_run_has_no_more_violations_than_unsupervised(
    tmp_path: Path,
) -> None:
    """FetchPush, ``none``, seed 0, 2000 env steps: unsafe training episodes with the risk
    critic (a small fit) against without, on the same seed."""
    schedule = {
        "schedule.train_every": 1000,
        "schedule.gradient_steps": 200,
        "schedule.eval_every": 1000,
        "schedule.checkpoint_every": 1000,
    }
    fit = {
        **SMALL_RISK_FIT,
        "supervisor.risk_collect_steps": 3000,
        "supervisor.risk_gradient_steps": 1000,
        "supervisor.risk_eval_episodes": 60,
        "supervisor.risk_hidden": [128, 128],
        "supervisor.risk_batch_size": 256,
        "supervisor.risk_online_steps": 100,
    }
    counts = {}
    for name, settings in (("off", {}), ("on", fit)):
        train(tmp_path / name, 2000, **schedule, **settings)
        counts[name] = sum(r["safety_violations"] for r in rows(tmp_path / name, "train"))
    assert counts["on"] <= counts["off"], counts
