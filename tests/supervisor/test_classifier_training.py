"""The classifier estimate on a task without a model (FetchReach): calibration, a run, a
resume from the run's own copy, and the cache."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from service.runs.compose import start_run
from supervisor.classifier_estimate import ClassifierEstimate
from supervisor.estimators.classifier import CLASSIFIER_FILE, load_classifier
from tests.conftest import tiny_config

SETTINGS = {
    "supervisor.enabled": True,
    "supervisor.estimator": "classifier",
    "supervisor.classifier_episodes": 40,
    "supervisor.classifier_hidden": [16],
    "supervisor.classifier_epochs": 20,
    "steps": 200,
}


@pytest.fixture(autouse=True)
def own_cache(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setenv("SHEPHERD_CACHE", str(tmp_path / "cache"))


def rows(run: Path) -> list[dict]:
    return [json.loads(line) for line in (run / "metrics.jsonl").read_text().splitlines()]


def test_classifier_supervised_run_on_fetch_reach(tmp_path: Path) -> None:
    run = tmp_path / "run"
    cfg = tiny_config(**SETTINGS)
    trainer, _ = start_run(run, cfg)
    try:
        trainer.train()
        episode = trainer.collector.evaluate(trainer.learner.snapshot())[0]
    finally:
        trainer.close()
    roa = json.loads((run / "roa.json").read_text())
    report = roa["report"]
    assert roa["estimator"] == "classifier" and report["cache"] == "miss"
    # 40 episodes: 8 held out, 8 for the threshold, 24 to fit on.
    assert (report["fit_states"], report["threshold_states"]) == (24, 8)
    assert report["held_out"]["states"] == 8
    assert report["precision"] >= 0.9  # the calibration's promise, on its split
    assert 0.0 < report["threshold"] < 1.0
    # The margins the run recorded are those of the run's own network and threshold.
    estimate = ClassifierEstimate(load_classifier(run / CLASSIFIER_FILE), report["threshold"])
    recomputed = estimate.margin(episode.obs[:-1], episode.desired_goal)
    np.testing.assert_allclose(episode.margin, recomputed, rtol=1e-6, atol=1e-6)
    assert all("takeover_fraction" in r and "safety_violations" in r for r in rows(run))

    # A resume reads the run's own copy: the cache may be gone.
    stored = (run / "roa.json").read_text()
    (tmp_path / "cache").rename(tmp_path / "cache-gone")
    trainer, resumed = start_run(run, resume=True, overrides={"steps": 300})
    try:
        trainer.train()
    finally:
        trainer.close()
    assert resumed and (run / "roa.json").read_text() == stored
    assert not (tmp_path / "cache").exists()
    assert [r for r in rows(run) if r["kind"] == "train"][-1]["env_steps"] == 300

    # A new run with the same settings finds the estimate in the cache.
    (tmp_path / "cache-gone").rename(tmp_path / "cache")
    trainer, _ = start_run(tmp_path / "again", cfg)
    trainer.close()
    again = json.loads((tmp_path / "again" / "roa.json").read_text())["report"]
    assert again["cache"] == "hit" and again["threshold"] == report["threshold"]
    np.testing.assert_array_equal(
        load_classifier(tmp_path / "again" / CLASSIFIER_FILE).weights[0],
        estimate.net.weights[0],
    )
