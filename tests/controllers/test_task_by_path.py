"""Tasks named by import path (``module:EnvId-v0``), as ``gymnasium.make`` takes them: the
module is imported, registers its environment (and here its family, with a guide), and
the id trains; an environment that lacks what Shepherd needs is refused in one line that
names what is missing."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from clients.cli import main
from tests.controllers.reach_target import LACKING, MODULE

TASK = f"{MODULE}:ReachTarget-v0"
TINY = [
    "--steps",
    "300",
    "--eval-every",
    "100",
    "--set",
    "schedule.test_set_size=5",
    "--set",
    "td3.hidden=[16]",
    "--set",
    "td3.batch_size=16",
    "--set",
    "schedule.gradient_steps=10",
    "--set",
    "schedule.learning_starts=100",
    "--set",
    "schedule.train_every=100",
    "--set",
    "schedule.checkpoint_every=100",
    "--no-progress",
]


def test_a_task_by_import_path_trains_with_its_own_guide(tmp_path: Path, capsys) -> None:
    run = tmp_path / "run"
    argv = ["train", "--task", TASK, "--method", "linear", *TINY, "--run-dir", str(run)]
    assert main(argv) == 0
    assert f"training {TASK} with method 'linear'" in capsys.readouterr().out
    rows = [json.loads(line) for line in (run / "metrics.jsonl").read_text().splitlines()]
    train = [r for r in rows if r["kind"] == "train"]
    evals = [r for r in rows if r["kind"] == "eval"]
    assert train[-1]["env_steps"] == 300 and [r["env_steps"] for r in evals] == [100, 200, 300]
    # The module's family came with its guide: the BC term imitated it.
    assert all(r["bc_loss"] > 0.0 for r in train if r["gradient_steps"] > 0)
    assert all(0.0 <= r["success_rate"] <= 1.0 for r in evals)
    assert json.loads((run / "config.json").read_text())["config"]["task"] == TASK
    # A resume imports the module again from the stored id.
    assert main(["train", "--resume", str(run), "--steps", "400", "--no-progress"]) == 0


@pytest.mark.parametrize(
    ("task", "message"),
    [
        *[(f"{MODULE}:{env_id}", phrase) for env_id, (_, phrase) in LACKING.items()],
        ("no_such_tasks:ReachTarget-v0", "cannot import task module 'no_such_tasks'"),
        (f"{MODULE}:ReachTargit-v0", "its module registers no gymnasium id 'ReachTargit-v0'"),
        ("not-a-module:ReachTarget-v0", "'not-a-module' is not a module name"),
    ],
)
def test_a_task_lacking_what_shepherd_needs_is_refused_in_one_line(
    tmp_path: Path, capsys, task: str, message: str
) -> None:
    run = tmp_path / "run"
    assert main(["train", "--task", task, *TINY, "--run-dir", str(run)]) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and message in err and task in err
    assert not run.exists()
