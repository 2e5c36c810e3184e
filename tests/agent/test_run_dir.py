import json

import numpy as np
import pytest
import torch

from agent.config import TrainConfig
from agent.run_dir import RunDirectory, RunDirError


def test_create_refuses_a_directory_that_holds_anything(tmp_path):
    (tmp_path / "notes.txt").write_text("keep me")
    with pytest.raises(RunDirError, match="not empty and holds no Shepherd run"):
        RunDirectory.create(tmp_path, TrainConfig())
    assert (tmp_path / "notes.txt").read_text() == "keep me"
    assert not (tmp_path / "config.json").exists()


def test_create_refuses_an_existing_run_and_points_to_resume(tmp_path):
    RunDirectory.create(tmp_path / "r", TrainConfig())
    before = (tmp_path / "r" / "config.json").read_bytes()
    with pytest.raises(RunDirError, match="--resume"):
        RunDirectory.create(tmp_path / "r", TrainConfig().with_overrides({"seed": 1}))
    assert (tmp_path / "r" / "config.json").read_bytes() == before


def test_open_rejects_foreign_and_unreadable_directories(tmp_path):
    with pytest.raises(RunDirError, match="does not exist"):
        RunDirectory.open(tmp_path / "missing")
    with pytest.raises(RunDirError, match="not a Shepherd run directory"):
        RunDirectory.open(tmp_path)
    (tmp_path / "config.json").write_text("{not json")
    with pytest.raises(RunDirError, match="cannot read"):
        RunDirectory.open(tmp_path).load_config()
    (tmp_path / "config.json").write_text(json.dumps({"format": "other", "config": {}}))
    with pytest.raises(RunDirError, match="not a Shepherd run config"):
        RunDirectory.open(tmp_path).load_config()


def test_a_held_run_refuses_a_second_holder_until_released(tmp_path):
    RunDirectory.create(tmp_path / "r", TrainConfig())
    first = RunDirectory.open(tmp_path / "r")
    first.hold()
    files = sorted(p.name for p in (tmp_path / "r").iterdir())
    second = RunDirectory.open(tmp_path / "r")
    with pytest.raises(RunDirError, match="'.*r' is being trained by another process"):
        second.hold()
    assert sorted(p.name for p in (tmp_path / "r").iterdir()) == files == ["config.json"]
    first.release()
    second.hold()
    second.release()


def test_checkpoint_round_trip_keeps_numpy_and_torch_state(tmp_path):
    run = RunDirectory.create(tmp_path / "r", TrainConfig())
    state = {
        "learner": {
            "td3": {"w": torch.arange(3.0)},
            "buffer": {"obs": np.arange(6, dtype=np.float32).reshape(3, 2)},
            "obs_norm": {"sum": np.ones(2), "count": 4},
            "goal_norm": {"sum": np.zeros(1), "count": 4},
            "rng": np.random.default_rng(0).bit_generator.state,
        },
        "counters": {"env_steps": 7},
    }
    run.save_checkpoint(state)
    loaded = run.load_checkpoint()
    assert loaded is not None
    np.testing.assert_array_equal(
        loaded["learner"]["buffer"]["obs"], state["learner"]["buffer"]["obs"]
    )
    assert torch.equal(loaded["learner"]["td3"]["w"], torch.arange(3.0))
    assert loaded["learner"]["rng"] == state["learner"]["rng"]
    assert loaded["counters"]["env_steps"] == 7
    assert not (tmp_path / "r" / "checkpoint.pt.tmp").exists()


def test_corrupt_checkpoint_is_a_clear_error(tmp_path):
    run = RunDirectory.create(tmp_path / "r", TrainConfig())
    run.checkpoint_path.write_bytes(b"garbage")
    with pytest.raises(RunDirError, match="cannot read checkpoint"):
        run.load_checkpoint()


def test_truncate_metrics_keeps_rows_up_to_the_checkpoint(tmp_path):
    run = RunDirectory.create(tmp_path / "r", TrainConfig())
    for steps in (1000, 2000, 3000):
        run.append_metrics({"kind": "train", "env_steps": steps})
    run.truncate_metrics(2000)
    assert [r["env_steps"] for r in run.read_metrics()] == [1000, 2000]
