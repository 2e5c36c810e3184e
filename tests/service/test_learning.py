"""Learning, shown by training: slow runs at the paper's settings (run with -m slow)."""

import pytest

from agent.config import TrainConfig
from service.jobs import start_run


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
