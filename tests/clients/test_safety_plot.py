"""``shepherd plot --safety``: the figure per task from real short runs (FetchPush with and
without the risk supervisor, two seeds each; FetchReach alone), and the numbers it drew."""

from __future__ import annotations

import csv
import json
from pathlib import Path

import numpy as np
import pytest

from clients.cli import main
from clients.safety_figure import SafetyCurve, successes_per_violation, summary_lines
from service.runs.compose import start_run
from tests.conftest import SMALL_RISK_FIT, tiny_config

SUPERVISED = {
    **SMALL_RISK_FIT,
    "supervisor.takeover_margin": 0.5,
}
SHORT = {"schedule.eval_every": 100, "schedule.test_set_size": 3}


@pytest.fixture(autouse=True)
def own_cache(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setenv("SHEPHERD_CACHE", str(tmp_path / "cache"))


def train(run: Path, task: str, seed: int, steps: int, **settings) -> list[dict]:
    trainer, _ = start_run(run, tiny_config(task=task, seed=seed, steps=steps, **SHORT, **settings))
    try:
        trainer.train()
    finally:
        trainer.close()
    return [json.loads(line) for line in (run / "metrics.jsonl").read_text().splitlines()]


def drawn(path: Path) -> dict[tuple[str, str], dict[int, tuple[float, float, int]]]:
    """The CSV beside a figure: per (supervisor, metric), step -> (mean, std, seeds)."""
    out: dict[tuple[str, str], dict[int, tuple[float, float, int]]] = {}
    with path.open() as f:
        for row in csv.DictReader(f):
            point = (float(row["mean"]), float(row["std"]), int(row["seeds"]))
            out.setdefault((row["supervisor"], row["metric"]), {})[int(row["env_steps"])] = point
    return out


def test_the_safety_figure_draws_each_task_supervisor_on_against_off_over_seeds(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    grid = tmp_path / "grid"
    metrics = {}
    for name, settings in (("on", SUPERVISED), ("off", {})):
        for seed in (0, 1):
            run = grid / f"{name}-{seed}"
            metrics[name, seed] = train(run, "FetchPush-v4", seed, 300, **settings)
    train(tmp_path / "reach", "FetchReach-v4", 0, 200)
    out = tmp_path / "figs" / "safety.png"
    capsys.readouterr()
    # A folder that is no run directory stands for the runs below it.
    assert main(["plot", "--safety", str(grid), str(tmp_path / "reach"), "-o", str(out)]) == 0
    printed = capsys.readouterr().out
    push = tmp_path / "figs" / "safety-FetchPush-v4.png"
    reach = tmp_path / "figs" / "safety-FetchReach-v4.png"
    for figure in (push, reach):
        assert figure.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n" and figure.stat().st_size > 10_000
        assert f"wrote {figure} and {figure.with_suffix('.csv')}" in printed
    assert "FetchPush-v4 none, supervisor on: 2 seed(s)" in printed
    assert "FetchPush-v4 none, supervisor off: 2 seed(s)" in printed

    numbers = drawn(push.with_suffix(".csv"))
    for name in ("on", "off"):
        runs = [metrics[name, seed] for seed in (0, 1)]
        # Cumulative unsafe training episodes at every round, over the two seeds.
        cumulative = np.array(
            [np.cumsum([r["safety_violations"] for r in m if r["kind"] == "train"]) for m in runs]
        )
        steps = [r["env_steps"] for r in runs[0] if r["kind"] == "train"]
        assert sorted(numbers[name, "violations"]) == steps == [100, 200, 300]
        for i, step in enumerate(steps):
            mean, std, seeds = numbers[name, "violations"][step]
            assert seeds == 2
            assert mean == pytest.approx(cumulative[:, i].mean())
            assert std == pytest.approx(cumulative[:, i].std())
        # Training successes so far: each round's success rate times its episodes.
        successes = np.array(
            [
                np.cumsum([r["train_success_rate"] * 2 for r in m if r["kind"] == "train"])
                for m in runs
            ]
        )
        assert all(r["episodes"] == 2 * r["round"] for m in runs for r in m if r["kind"] == "train")
        assert [p[0] for p in numbers[name, "successes"].values()] == pytest.approx(
            successes.mean(axis=0)
        )
        final = numbers[name, "violations"][300][0]
        group_line = next(
            line
            for line in printed.splitlines()
            if line.startswith(f"FetchPush-v4 none, supervisor {name}:")
        )
        if final > 0:
            ratio = successes[:, -1].mean() / final
            assert f"{ratio:.3g} training successes per unsafe episode" in group_line
        else:  # no unsafe episode: no measure to print
            assert "training successes per unsafe episode" not in group_line
        success = np.array([[r["success_rate"] for r in m if r["kind"] == "eval"] for m in runs])
        drawn_success = numbers[name, "success_rate"]
        assert list(drawn_success) == [100, 200, 300]
        assert [p[0] for p in drawn_success.values()] == pytest.approx(success.mean(axis=0))
        assert [p[1] for p in drawn_success.values()] == pytest.approx(success.std(axis=0))
    # The policy alone is drawn for the supervised runs only, from their unsupervised evaluations.
    bare = np.array(
        [
            [r["success_rate_unsupervised"] for r in metrics["on", s] if r["kind"] == "eval"]
            for s in (0, 1)
        ]
    )
    assert [p[0] for p in numbers["on", "success_rate_unsupervised"].values()] == pytest.approx(
        bare.mean(axis=0)
    )
    assert ("off", "success_rate_unsupervised") not in numbers
    assert all(p[0] == 0.0 for p in numbers["off", "takeover_fraction"].values())
    takeovers = [
        [r["takeover_fraction"] for r in metrics["on", s] if r["kind"] == "train"] for s in (0, 1)
    ]
    assert [p[0] for p in numbers["on", "takeover_fraction"].values()] == pytest.approx(
        np.mean(takeovers, axis=0)
    )
    assert set(drawn(reach.with_suffix(".csv"))) == {
        ("off", "success_rate"),
        ("off", "violations"),
        ("off", "takeover_fraction"),
        ("off", "successes"),
    }


def test_a_folder_without_runs_is_refused_in_one_line(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    (tmp_path / "empty").mkdir()
    assert main(["plot", "--safety", str(tmp_path / "empty")]) == 2
    err = capsys.readouterr().err.strip()
    assert err == f"shepherd: error: '{tmp_path / 'empty'}' is no run directory and holds none"


def curve(method: str, supervised: bool, metric: str, last: float) -> SafetyCurve:
    steps = np.array([1000, 2000])
    return SafetyCurve(
        "T", method, supervised, metric, (0, 1), steps, np.array([0.0, last]), np.zeros(2)
    )


def test_recovery_rls_measure_on_hand_built_curves() -> None:
    curves = [
        curve("none", False, "violations", 800.0),
        curve("none", False, "successes", 40.0),
        curve("none", True, "violations", 50.0),
        curve("none", True, "successes", 700.0),
        curve("qfilter", False, "violations", 4.0),
        curve("qfilter", False, "successes", 600.0),
        curve("qfilter", True, "violations", 0.0),
        curve("qfilter", True, "successes", 750.0),
    ]
    ratios = successes_per_violation(curves)
    assert ratios[("T", "none", False)] == pytest.approx(0.05)
    assert ratios[("T", "none", True)] == pytest.approx(14.0)
    assert ratios[("T", "qfilter", True)] == float("inf")
    lines = summary_lines(curves)
    assert (
        "T none: the supervisor gives 280 times the training successes per unsafe episode "
        "of the unsupervised run" in lines
    )
    assert "T qfilter: supervised, no training episode was unsafe" in lines
    assert any(
        line.startswith("T none, supervisor on:") and "14 training successes" in line
        for line in lines
    )
