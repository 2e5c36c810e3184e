"""Every metrics row as TensorBoard scalars: read back with TensorBoard's own reader, each
row's numeric fields at its env steps, once, a resume after a kill included."""

from __future__ import annotations

import json
from collections import Counter
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

from agent.config import TrainConfig
from agent.run_dir import FORMAT, RunDirectory
from agent.tensorboard_log import EVENT_FILE_GLOB, scalars
from service.runs.compose import start_run
from tests.conftest import tiny_config
from tests.service.runs.test_jobs import train_until_killed


def events(run_dir: Path) -> dict[str, list[tuple[int, float]]]:
    """Per tag, the (step, value) of every scalar event TensorBoard reads in the directory."""
    reader = EventAccumulator(str(run_dir), size_guidance={"scalars": 0})  # 0: keep all
    reader.Reload()
    return {
        tag: [(e.step, e.value) for e in reader.Scalars(tag)] for tag in reader.Tags()["scalars"]
    }


def assert_mirrors(run_dir: Path) -> None:
    """The event files hold exactly the numeric fields of metrics.jsonl's rows: each at
    its row's env steps, under KIND/FIELD, once (to float32, TensorBoard's number)."""
    rows = RunDirectory.open(run_dir).read_metrics()
    read = events(run_dir)
    expected: dict[str, list[tuple[int, float]]] = {}
    for row in rows:
        for tag, value in scalars(row).items():
            expected.setdefault(tag, []).append((row["env_steps"], float(np.float32(value))))
    assert sorted(read) == sorted(expected)
    for tag, points in expected.items():
        assert sorted(read[tag]) == sorted(points), tag
        assert max(Counter(step for step, _ in read[tag]).values()) == 1, tag


def test_scalars_are_the_rows_numeric_fields_under_their_kind() -> None:
    row: dict[str, Any] = {
        "kind": "eval",
        "env_steps": 2000,
        "success_rate": 0.5,
        "episodes": 3,
        "safety_violations/object_off_the_table": 1,
        "train_success_rate": None,  # no success on this task
        "takeover_states": [[0.1, 0.2]],
        "flag": True,
    }
    assert scalars(row) == {
        "eval/success_rate": 0.5,
        "eval/episodes": 3.0,
        "eval/safety_violations/object_off_the_table": 1.0,
    }


def test_every_row_is_in_tensorboard_at_its_env_steps(tmp_path: Path, tiny: TrainConfig) -> None:
    trainer, _ = start_run(tmp_path / "r", tiny)
    trainer.train()
    trainer.close()
    assert_mirrors(tmp_path / "r")
    read = events(tmp_path / "r")
    # The figures the dashboard draws, under TensorBoard's namespaces.
    assert [step for step, _ in read["eval/success_rate"]] == [200, 400]
    assert [step for step, _ in read["train/critic_loss"]] == [100, 200, 300, 400]
    for tag in ("train/takeover_fraction", "train/safety_violations", "eval/mean_return"):
        assert tag in read


def test_a_resume_after_a_kill_keeps_each_row_once(tmp_path: Path, tiny: TrainConfig) -> None:
    # Killed after round 3 (300 steps): its event file has rows up to 300, its last
    # checkpoint is at 200, and the resume trains rounds 3 and 4 again.
    train_until_killed(start_run(tmp_path / "r", tiny)[0], 300)
    assert max(s for s, _ in events(tmp_path / "r")["train/critic_loss"]) == 300
    resumed, was_resumed = start_run(tmp_path / "r", resume=True)
    assert was_resumed and resumed.counters.env_steps == 200
    resumed.train()
    resumed.close()
    assert len(list((tmp_path / "r").glob(EVENT_FILE_GLOB))) == 1
    assert_mirrors(tmp_path / "r")
    assert [s for s, _ in events(tmp_path / "r")["train/critic_loss"]] == [100, 200, 300, 400]


def test_extending_a_run_from_before_the_setting_writes_its_earlier_rows_too(
    tmp_path: Path,
) -> None:
    # A run trained before the setting existed: no event file, no field in its config.
    trainer, _ = start_run(tmp_path / "r", tiny_config(tensorboard=False, steps=200))
    trainer.train()
    trainer.close()
    assert not list((tmp_path / "r").glob(EVENT_FILE_GLOB))
    stored = json.loads((tmp_path / "r" / "config.json").read_text())
    del stored["config"]["tensorboard"]
    (tmp_path / "r" / "config.json").write_text(json.dumps(stored))
    more, _ = start_run(tmp_path / "r", resume=True, overrides={"steps": 400})
    more.train()
    more.close()
    assert_mirrors(tmp_path / "r")
    assert [s for s, _ in events(tmp_path / "r")["eval/success_rate"]] == [200, 400]


def test_the_switch_is_on_by_default_and_old_configs_load_with_it(tmp_path: Path) -> None:
    assert TrainConfig().tensorboard is True
    stored = TrainConfig().model_dump(mode="json")
    del stored["tensorboard"]  # a run directory written before the setting existed
    tmp_path.joinpath("config.json").write_text(json.dumps({"format": FORMAT, "config": stored}))
    assert RunDirectory.open(tmp_path).load_config().tensorboard is True
    with pytest.raises(ValueError, match="tensorboard"):
        TrainConfig.build({"tensorboard": "sometimes"})
