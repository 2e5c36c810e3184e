"""Shared fixtures: small real configurations that train in seconds."""

from __future__ import annotations

from typing import Any

import pytest
import torch

import supervisor.estimators  # noqa: F401  (the built-in estimators' settings: a config needs them)
from agent.config import TrainConfig

torch.set_num_threads(1)

SMALL_RISK_FIT: dict[str, Any] = {
    "supervisor.enabled": True,
    "supervisor.estimator": "risk",
    "supervisor.risk_collect_steps": 1000,
    "supervisor.risk_gradient_steps": 200,
    "supervisor.risk_eval_episodes": 30,
    "supervisor.risk_hidden": [32, 32],
    "supervisor.risk_batch_size": 64,
    "supervisor.risk_online_steps": 20,
    "supervisor.risk_min_unsafe": 1,
}
"""A supervised run's risk critic fitted small: for tests of the loop around it, not of its
quality (``tiny_config(**SMALL_RISK_FIT)``)."""


def tiny_config(**overrides: Any) -> TrainConfig:
    """FetchReach with small networks and a short schedule: real MuJoCo, seconds to run."""
    data: dict[str, Any] = {
        "task": "FetchReach-v4",
        "steps": 400,
        "td3": {"hidden": [32, 32], "batch_size": 32},
        "replay": {"capacity": 10_000},
        "schedule": {
            "train_every": 100,
            "gradient_steps": 20,
            "learning_starts": 100,
            "eval_every": 200,
            "checkpoint_every": 200,
            "test_set_size": 3,
        },
    }
    for key, value in overrides.items():
        node = data
        *parents, leaf = key.split(".")
        for part in parents:
            node = node.setdefault(part, {})
        node[leaf] = value
    return TrainConfig.build(data)


@pytest.fixture
def tiny() -> TrainConfig:
    return tiny_config()
