"""A supervised run's evaluations, with the policy alone beside them: real MuJoCo, a real
risk fit (small), real collectors (in this process, in a child, on a worker over Zenoh)."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from agent.config import ExplorationConfig
from agent.progress import no_progress
from agent.training import UNSUPERVISED_VIOLATIONS
from clients.cli import main
from clients.cli.eval import evaluate
from clients.cli.export import load_source, snapshot_of
from controllers.tasks import GymTask
from service.runs.collection import LocalCollector, ProcessCollector
from service.runs.compose import start_run, supervisor_for
from tests.conftest import SMALL_RISK_FIT, tiny_config

TASK = "FetchPush-v4"
SMALL_FIT = {
    **SMALL_RISK_FIT,
    # The guide takes over at almost any risk and never hands back: the supervised
    # evaluation is the guide's, unlike the policy alone.
    "supervisor.takeover_margin": 0.99,
    "supervisor.release_margin": 1.0,
}
SCHEDULE = {"schedule.eval_every": 100, "schedule.test_set_size": 4}
TIMING = {"wall_time", "steps_per_second", "train_seconds", "risk_seconds"}
BARE = {"success_rate_unsupervised", "mean_return_unsupervised", "safety_violations_unsupervised"}


@pytest.fixture(autouse=True)
def own_cache(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setenv("SHEPHERD_CACHE", str(tmp_path / "cache"))


def rows(run: Path, kind: str) -> list[dict]:
    lines = (run / "metrics.jsonl").read_text().splitlines()
    return [
        {k: v for k, v in r.items() if k not in TIMING}
        for r in map(json.loads, lines)
        if r["kind"] == kind
    ]


def train(run: Path, **settings) -> None:
    trainer, _ = start_run(run, tiny_config(task=TASK, steps=200, **SCHEDULE, **settings))
    try:
        trainer.train()
    finally:
        trainer.close()


def test_a_supervised_run_also_evaluates_the_policy_alone_and_changes_nothing_else(
    tmp_path: Path,
) -> None:
    train(tmp_path / "both", **SMALL_FIT)
    train(tmp_path / "supervised", **SMALL_FIT, **{"schedule.eval_unsupervised": False})
    # The second pass draws nothing the run's other numbers depend on: training and the
    # supervised evaluation are exactly those of the run without it.
    assert rows(tmp_path / "both", "train") == rows(tmp_path / "supervised", "train")
    evals, supervised = rows(tmp_path / "both", "eval"), rows(tmp_path / "supervised", "eval")
    assert len(evals) == len(supervised) == 2
    assert [{k: r[k] for k in s} for r, s in zip(evals, supervised, strict=True)] == supervised
    for r, s in zip(evals, supervised, strict=True):
        assert set(r) - set(s) == BARE | {
            k.replace("safety_violations/", UNSUPERVISED_VIOLATIONS)
            for k in s
            if k.startswith("safety_violations/")
        }
        # The supervisor acted in the supervised pass, and not in the unsupervised one.
        assert r["takeover_fraction"] > 0.5 and r["mean_return_unsupervised"] != r["mean_return"]
    # The unsupervised figures are the policy alone on the test set: what `shepherd eval --supervisor
    # off` gives for the run's final policy.
    alone = evaluate(load_source(str(tmp_path / "both")), False, None)
    last = evals[-1]
    assert alone.supervisor is False and alone.episodes == 4
    assert last["success_rate_unsupervised"] == alone.success_rate
    assert last["mean_return_unsupervised"] == pytest.approx(alone.mean_return)
    assert last["safety_violations_unsupervised"] == alone.unsafe_episodes
    assert {
        k[len(UNSUPERVISED_VIOLATIONS) :]: v
        for k, v in last.items()
        if k.startswith(UNSUPERVISED_VIOLATIONS)
    } == {name.replace(" ", "_"): n for name, n in alone.unsafe_by.items()}
    # A child-process collector runs the unsupervised pass as this process's does.
    loaded = load_source(str(tmp_path / "both"))
    task = GymTask(TASK)
    cfg = loaded.config
    assert cfg is not None
    guard = supervisor_for(tmp_path / "both", cfg, task, task.info().shape, no_progress)
    policy = snapshot_of(loaded.policy)
    local = LocalCollector(task, 0, ExplorationConfig(), 4, guard.supervisor)
    child = ProcessCollector(TASK, 0, ExplorationConfig(), 4, supervisor=guard.supervisor)
    try:
        bare_child = child.evaluate(policy, unsupervised=True)
    finally:
        child.close()
    bare_local = local.evaluate(policy, unsupervised=True)
    assert [e.actions.tolist() for e in bare_child] == [e.actions.tolist() for e in bare_local]
    assert not any(e.guide_acted.any() for e in bare_local)
    supervised_local = local.evaluate(policy)
    assert len(supervised_local[0].guide_acted) == len(supervised_local[0])


def test_unsupervised_runs_and_runs_that_do_not_supervise_evaluations_evaluate_once(
    tmp_path: Path,
) -> None:
    train(tmp_path / "off")
    train(tmp_path / "train-only", **SMALL_FIT, **{"supervisor.in_evaluation": False})
    for name in ("off", "train-only"):
        evals = rows(tmp_path / name, "eval")
        assert len(evals) == 2
        assert all(not any(k.endswith("_unsupervised") for k in r) for r in evals)
        assert all(r["takeover_fraction"] == 0.0 for r in evals)


def test_on_a_simulator_worker_the_unsupervised_evaluation_equals_the_local_one(
    tmp_path: Path,
) -> None:
    argv = [
        "train",
        "--task",
        TASK,
        "--supervisor",
        "on",
        "--steps",
        "200",
        "--eval-every",
        "100",
        "--no-progress",
        "--set",
        "schedule.test_set_size=4",
        "--set",
        "schedule.train_every=100",
        "--set",
        "schedule.learning_starts=100",
        "--set",
        "schedule.gradient_steps=20",
        "--set",
        "td3.hidden=[16]",
    ]
    for key, value in SMALL_FIT.items():
        if key != "supervisor.enabled":
            argv += ["--set", f"{key}={json.dumps(value)}"]
    assert main([*argv, "--run-dir", str(tmp_path / "local")]) == 0
    assert main([*argv, "--workers", "1", "--run-dir", str(tmp_path / "remote")]) == 0
    local, remote = rows(tmp_path / "local", "eval"), rows(tmp_path / "remote", "eval")
    assert remote == local
    assert len(local) == 2 and all(set(r) >= BARE for r in local)
    # The worker ran the unsupervised pass without the supervisor, and the other with it.
    assert all(r["mean_return_unsupervised"] != r["mean_return"] for r in remote)
