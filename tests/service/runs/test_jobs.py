"""Whole runs on real MuJoCo: determinism, resume equality, and what a run directory holds."""

import json

import pytest

from agent.config import ConfigError
from agent.run_dir import RunDirError
from service.runs.compose import ResumeMismatchError, start_run
from tests.conftest import tiny_config

TIMING = {"wall_time", "steps_per_second", "train_seconds"}


def learning_rows(run_dir):
    rows = [json.loads(line) for line in (run_dir / "metrics.jsonl").read_text().splitlines()]
    return [{k: v for k, v in row.items() if k not in TIMING} for row in rows]


def test_run_directory_holds_config_metrics_and_checkpoint(tmp_path, tiny):
    trainer, resumed = start_run(tmp_path / "run", tiny)
    assert not resumed
    last = trainer.train()
    assert last is not None and last["env_steps"] == 400 and last["episodes"] == 3
    files = {p.name for p in (tmp_path / "run").iterdir()}
    assert {"config.json", "metrics.jsonl", "checkpoint.pt"} <= files
    rows = [json.loads(x) for x in (tmp_path / "run" / "metrics.jsonl").read_text().splitlines()]
    train_rows = [r for r in rows if r["kind"] == "train"]
    eval_rows = [r for r in rows if r["kind"] == "eval"]
    assert [r["env_steps"] for r in train_rows] == [100, 200, 300, 400]
    assert [r["env_steps"] for r in eval_rows] == [200, 400]
    for key in ("critic_loss", "actor_loss", "q_mean", "steps_per_second", "wall_time"):
        assert all(key in r for r in train_rows), key
    assert all(0.0 <= r["success_rate"] <= 1.0 for r in eval_rows)
    # Critic targets are clipped to [-1/(1-gamma), 0]: Q estimates stay in range.
    assert all(-50.0 <= r["q_mean"] <= 1.0 for r in train_rows)


def test_same_seed_same_metrics_other_seed_other_metrics(tmp_path, tiny):
    a, _ = start_run(tmp_path / "a", tiny)
    a.train()
    b, _ = start_run(tmp_path / "b", tiny)
    b.train()
    c, _ = start_run(tmp_path / "c", tiny.with_overrides({"seed": 1}))
    c.train()
    assert learning_rows(tmp_path / "a") == learning_rows(tmp_path / "b")
    assert learning_rows(tmp_path / "a") != learning_rows(tmp_path / "c")


class Killed(Exception):
    pass


def train_until_killed(trainer, env_steps):
    """Train, and die right after the round that reaches ``env_steps``, as a kill would."""

    def kill(progress):
        if progress.env_steps == env_steps:
            raise Killed

    trainer.on_progress = kill
    with pytest.raises(Killed):
        trainer.train()
    trainer.close()


@pytest.mark.parametrize("overlap", [False, True], ids=["synchronous", "overlapped"])
def test_resumed_run_equals_uninterrupted_run(tmp_path, overlap):
    tiny = tiny_config(**{"schedule.overlap": overlap})
    full, _ = start_run(tmp_path / "full", tiny)
    full.train()
    full.close()

    # Killed after round 3 (300 steps): the last checkpoint is the one at 200 steps.
    train_until_killed(start_run(tmp_path / "part", tiny)[0], 300)
    resumed, was_resumed = start_run(tmp_path / "part", resume=True)
    assert was_resumed and resumed.counters.env_steps == 200
    resumed.train()
    resumed.close()
    assert learning_rows(tmp_path / "part") == learning_rows(tmp_path / "full")


def test_resume_can_extend_a_finished_run(tmp_path, tiny):
    trainer, _ = start_run(tmp_path / "r", tiny.with_overrides({"steps": 200}))
    trainer.train()
    with pytest.raises(RunDirError, match="being trained by another process"):
        start_run(tmp_path / "r", resume=True, overrides={"steps": 400})  # still held
    assert json.loads((tmp_path / "r" / "config.json").read_text())["config"]["steps"] == 200
    trainer.close()  # which releases the run
    more, _ = start_run(tmp_path / "r", resume=True, overrides={"steps": 400})
    assert more.counters.env_steps == 200 and more.cfg.steps == 400
    assert more.train()["env_steps"] == 400
    more.close()
    assert json.loads((tmp_path / "r" / "config.json").read_text())["config"]["steps"] == 400


def test_resume_after_kill_between_checkpoints_drops_later_rows(tmp_path, tiny):
    cfg = tiny.with_overrides({"steps": 400, "schedule.checkpoint_every": 200})
    trainer, _ = start_run(tmp_path / "r", cfg)
    trainer.train()
    trainer.close()
    # Simulate a kill after a later round: an extra row beyond the checkpoint's steps.
    with open(tmp_path / "r" / "metrics.jsonl", "a") as f:
        f.write(json.dumps({"kind": "train", "env_steps": 500}) + "\n")
    again, _ = start_run(tmp_path / "r", resume=True)
    again.close()
    assert again.counters.env_steps == 400
    assert max(r["env_steps"] for r in learning_rows(tmp_path / "r")) == 400


def test_resume_that_disagrees_is_refused_and_changes_nothing(tmp_path, tiny):
    trainer, _ = start_run(tmp_path / "r", tiny)
    trainer.train()
    trainer.close()
    before = {p.name: p.read_bytes() for p in (tmp_path / "r").iterdir()}
    with pytest.raises(ResumeMismatchError, match="seed=5"):
        start_run(tmp_path / "r", resume=True, overrides={"seed": 5})
    with pytest.raises(ResumeMismatchError, match="task='FetchPush-v4'"):
        start_run(tmp_path / "r", resume=True, overrides={"task": "FetchPush-v4"})
    with pytest.raises(ConfigError, match="steps"):
        start_run(tmp_path / "r", resume=True, overrides={"steps": -1})
    with pytest.raises(ConfigError, match="unknown setting 'td3.nope'"):
        start_run(tmp_path / "r", resume=True, overrides={"td3.nope": 1})
    # Restating what the run already has is no disagreement.
    again, _ = start_run(tmp_path / "r", resume=True, overrides={"seed": 0, "td3.hidden": [32, 32]})
    again.close()
    after = {p.name: p.read_bytes() for p in (tmp_path / "r").iterdir()}
    assert before == after


def test_resume_of_a_foreign_directory_is_refused(tmp_path):
    (tmp_path / "data.csv").write_text("1,2\n")
    with pytest.raises(RunDirError, match="not a Shepherd run directory"):
        start_run(tmp_path, resume=True)
    assert (tmp_path / "data.csv").read_text() == "1,2\n"


class VersionLog:
    """Wraps a real collector and notes which actor version each round was asked to use."""

    def __init__(self, inner):
        self.inner = inner
        self.versions = []

    def submit(self, policy, first_episode_id, min_steps):
        self.versions.append(policy.version)
        return self.inner.submit(policy, first_episode_id, min_steps)

    def evaluate(self, policy):
        return self.inner.evaluate(policy)

    def close(self):
        self.inner.close()


@pytest.mark.parametrize(("overlap", "expected"), [(False, [0, 1, 2, 3]), (True, [0, 0, 1, 2])])
def test_overlap_collects_each_round_with_the_actor_one_round_staler(tmp_path, overlap, expected):
    trainer, _ = start_run(tmp_path / "r", tiny_config(**{"schedule.overlap": overlap}))
    trainer.collector = log = VersionLog(trainer.collector)
    trainer.train()
    trainer.close()
    assert log.versions == expected


def test_box_observation_task_trains_without_her(tmp_path):
    cfg = tiny_config(task="Pendulum-v1", steps=400, **{"schedule.train_every": 200})
    trainer, _ = start_run(tmp_path / "pendulum", cfg)
    last = trainer.train()
    assert trainer.learner.buffer.her_ratio == 0.0
    assert last is not None and last["success_rate"] is None
    assert last["mean_return"] < 0.0  # Pendulum pays negative costs
    # No clipping range is known for this task's rewards, so none is applied.
    assert trainer.learner.td3.target_bounds is None


def test_each_predicate_is_counted_in_the_train_and_eval_rows(tmp_path):
    # Uniform random actions on FetchPush knock the block about and wander off.
    cfg = tiny_config(task="FetchPush-v4", steps=1000, **{"exploration.random_eps": 1.0})
    trainer, _ = start_run(tmp_path / "run", cfg)
    trainer.train()
    trainer.close()
    rows = learning_rows(tmp_path / "run")
    keys = [
        "safety_violations/object_off_the_table",
        "safety_violations/gripper_outside_its_workspace",
        "safety_violations/gripper_into_the_table",
    ]
    for row in rows:
        assert set(keys) <= set(row), row["kind"]
        # Each predicate counts episodes; the total counts an episode once.
        per = [row[k] for k in keys]
        assert max(per) <= row["safety_violations"] <= sum(per)
    train = [r for r in rows if r["kind"] == "train"]
    fired = {k: sum(r[k] for r in train) for k in keys}
    assert sum(fired.values()) > 0, fired
    assert any(r["kind"] == "eval" for r in rows)
