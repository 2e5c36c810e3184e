"""The value estimate on a task without a model (FetchReach): Q^G, calibration, a run."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
import torch

from agent.guide_q import GuideQ
from controllers.guides import resolve_guide
from service.runs.compose import start_run
from supervisor.estimators.registry import DEFAULT_TAKEOVER_MARGIN
from supervisor.value_estimate import ValueEstimate
from tests.conftest import tiny_config

SETTINGS = {
    "guidance.qg_collect_steps": 1000,
    "guidance.qg_gradient_steps": 1500,
    "supervisor.enabled": True,
    "supervisor.estimator": "value",
    "supervisor.calibration_episodes": 20,
    "steps": 200,
}


@pytest.fixture(autouse=True)
def own_cache(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setenv("SHEPHERD_CACHE", str(tmp_path / "cache"))


@pytest.mark.parametrize("judge", ["state", "action"])
def test_value_supervised_run_on_fetch_reach(tmp_path: Path, judge: str) -> None:
    run = tmp_path / "run"
    cfg = tiny_config(**SETTINGS, **{"supervisor.judge": judge})
    trainer, _ = start_run(run, cfg)
    try:
        trainer.train()
        episode = trainer.collector.evaluate(trainer.learner.snapshot())[0]
    finally:
        trainer.close()
    roa = json.loads((run / "roa.json").read_text())
    report = roa["report"]
    assert roa["estimator"] == "value" and report["cache"] == "miss"
    assert report["precision"] >= 0.9  # the calibration's promise
    assert -1 / (1 - cfg.td3.gamma) <= report["threshold"] < 0.0
    # The margins the run recorded are those of the run's own Q^G and threshold.
    shape = trainer.learner.task
    qg = GuideQ.from_state_dict(
        torch.load(run / "supervisor_guide_q.pt", weights_only=False), cfg, shape
    )
    estimate = ValueEstimate(qg, resolve_guide(cfg.task), report["threshold"])
    obs, goal = episode.obs[:-1], episode.desired_goal
    if judge == "state":
        recomputed = estimate.margin(obs, goal)
        np.testing.assert_allclose(episode.margin, recomputed, rtol=1e-4, atol=1e-5)
    else:
        # Where the learner acted, the margin recorded is Q^G's of the action it applied.
        mine = ~episode.guide_acted
        assert mine.any()
        recomputed = estimate.margin_after(obs[mine], goal[mine], episode.actions[mine])
        np.testing.assert_allclose(episode.margin[mine], recomputed, rtol=1e-4, atol=1e-5)
        assert (episode.margin[mine] >= DEFAULT_TAKEOVER_MARGIN).all()  # or it took over
    rows = [json.loads(line) for line in (run / "metrics.jsonl").read_text().splitlines()]
    assert all("takeover_fraction" in r and "safety_violations" in r for r in rows)
