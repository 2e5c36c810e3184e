"""A run whose losses or observations go non-finite stops with the reason, checkpoint intact."""

import numpy as np
import pytest

from agent.episode import Episode
from agent.training import TrainingDiverged, non_finite_episode
from service.runs.compose import start_run
from tests.conftest import tiny_config


def test_absurd_learning_rate_stops_the_run_before_its_checkpoint(tmp_path):
    # Adam moves every weight by about the learning rate per step: at 1e30 the critics'
    # outputs overflow float32 within the first round of gradient steps after learning starts.
    cfg = tiny_config(
        **{
            "td3.critic_lr": 1e30,
            "td3.actor_lr": 1e30,
            "schedule.checkpoint_every": 100,
            "schedule.learning_starts": 200,
        }
    )
    trainer, _ = start_run(tmp_path / "run", cfg)
    # Let the first round (no gradient steps yet) checkpoint, and keep its bytes.
    with pytest.raises(TrainingDiverged, match=r"critic_loss.*not finite.* at 200 env steps"):
        try:
            trainer.train()
        finally:
            trainer.close()
    rows = trainer.run.read_metrics()
    assert [r["env_steps"] for r in rows if r["kind"] == "train"] == [100]
    state = trainer.run.load_checkpoint()
    assert state is not None and state["counters"]["env_steps"] == 100
    weights = state["learner"]["td3"]
    assert all(bool(np.all(np.isfinite(v.numpy()))) for v in _tensors(weights))


def _tensors(tree):
    import torch

    if isinstance(tree, torch.Tensor):
        if tree.is_floating_point():
            yield tree
    elif isinstance(tree, dict):
        for v in tree.values():
            yield from _tensors(v)


def test_non_finite_observation_is_named():
    t = 3
    obs = np.zeros((t + 1, 4))
    obs[2, 1] = np.nan
    episode = Episode(
        7, 0, obs, np.zeros((t + 1, 3)), np.zeros((t, 3)), np.zeros((t, 2)), np.zeros(t), False, 0.0
    )
    assert non_finite_episode([episode]) == "obs of episode 7"
    finite = Episode(
        8,
        0,
        np.zeros((t + 1, 4)),
        np.zeros((t + 1, 3)),
        np.zeros((t, 3)),
        np.zeros((t, 2)),
        np.zeros(t),
        False,
        0.0,
    )
    assert non_finite_episode([finite]) is None
