"""Learning, shown by training: slow runs at the paper's settings (run with -m slow)."""

import json

import pytest

from agent.config import TrainConfig
from service.runs.compose import start_run


@pytest.mark.slow
def test_qfilter_learns_pick_and_place_with_its_guide(tmp_path, monkeypatch):
    """The paper's method on its best-guided task: at 30k env steps one seed scored 0.72
    on the 100 pairs (README); a cheaper Q^G and 30 pairs keep this to about 15 minutes."""
    monkeypatch.setenv("SHEPHERD_CACHE", str(tmp_path / "cache"))
    cfg = TrainConfig.build(
        {
            "task": "FetchPickAndPlace-v4",
            "method": "qfilter",
            "steps": 30_000,
            "seed": 0,
            "schedule": {"eval_every": 30_000, "checkpoint_every": 30_000, "test_set_size": 30},
            "guidance": {"qg_collect_steps": 20_000, "qg_gradient_steps": 5_000},
        }
    )
    trainer, _ = start_run(tmp_path / "run", cfg)
    try:
        last = trainer.train()
    finally:
        trainer.close()
    assert last is not None and last["success_rate"] >= 0.4


@pytest.mark.slow
def test_supervised_cartpole_learns_as_fast_without_a_single_unsafe_episode(tmp_path, monkeypatch):
    """The supervisor's promise on its model-based task: in the README's runs (seeds 0
    and 1) unguided TD3 + HER under the supervisor reached 1.00 by 40k env steps with no
    unsafe episode, and the guide stopped it no more from 30k on. 40k steps take about
    6 minutes here; the RoA estimate goes into the test's own cache."""
    monkeypatch.setenv("SHEPHERD_CACHE", str(tmp_path / "cache"))
    cfg = TrainConfig.build(
        {
            "task": "CartPoleGoal-v0",
            "steps": 40_000,
            "seed": 0,
            "schedule": {"eval_every": 40_000, "checkpoint_every": 40_000},
            "supervisor": {"enabled": True},
        }
    )
    trainer, _ = start_run(tmp_path / "run", cfg)
    try:
        last = trainer.train()
    finally:
        trainer.close()
    rows = [json.loads(r) for r in (tmp_path / "run" / "metrics.jsonl").read_text().splitlines()]
    train = [r for r in rows if r["kind"] == "train"]
    assert last is not None and last["success_rate"] >= 0.9
    assert sum(r["safety_violations"] for r in rows) == 0
    assert sum(r["takeover_fraction"] for r in train[:10]) > 0  # the guide did step in
    assert max(r["takeover_fraction"] for r in train[-5:]) < 0.05
