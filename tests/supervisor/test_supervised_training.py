"""Training with the supervisor on CartPoleGoal: real MuJoCo, real IPOPT, a tiny learner."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from agent.config import ConfigError, TrainConfig
from agent.rollout import episode_seeds, run_episode
from controllers.guides import resolve_guide
from controllers.tasks import GymTask
from service.runs.compose import start_run
from service.runs.roa_store import load_or_estimate
from supervisor.models import NoModelError
from supervisor.takeover import GuideSupervisor, TakeoverRule
from tests.conftest import tiny_config

# Small estimator settings: the test's point is the loop, not the estimate's quality.
FAST = {
    "supervisor.starts": 4,
    "supervisor.check_samples": 30,
    "supervisor.conservatism_samples": 30,
}


@pytest.fixture(autouse=True)
def own_cache(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setenv("SHEPHERD_CACHE", str(tmp_path / "cache"))


def cartpole_config(supervised: bool) -> TrainConfig:
    return tiny_config(
        task="CartPoleGoal-v0", steps=400, **{"supervisor.enabled": supervised}, **FAST
    )


def rows(run: Path, kind: str) -> list[dict]:
    lines = (run / "metrics.jsonl").read_text().splitlines()
    return [r for r in map(json.loads, lines) if r["kind"] == kind]


def test_supervised_run_has_fewer_violations_than_unsupervised_on_the_same_seeds(
    tmp_path: Path,
) -> None:
    totals = {}
    for supervised in (False, True):
        run = tmp_path / f"run-{supervised}"
        trainer, _ = start_run(run, cartpole_config(supervised))
        try:
            trainer.train()
        finally:
            trainer.close()
        train, evals = rows(run, "train"), rows(run, "eval")
        totals[supervised] = sum(r["safety_violations"] for r in train + evals)
        assert train[-1]["safety_violations_total"] == sum(r["safety_violations"] for r in train)
        if supervised:
            assert (run / "roa.json").exists()
            assert all(r["takeover_fraction"] > 0 for r in train)
            assert all(r["takeovers_per_episode"] >= 1 for r in train)
            # Where the guide took over, [*obs, *goal], one entry per takeover.
            assert all(len(s) == 4 + 2 for r in train for s in r["takeover_states"])
            assert sum(len(r["takeover_states"]) for r in train) >= len(train)
        else:
            assert all(r["takeover_fraction"] == 0.0 for r in train + evals)
    # An untrained actor with exploration noise drops the pole in every episode.
    assert totals[False] >= 4
    assert totals[True] < totals[False]
    assert totals[True] == 0


def test_episode_records_the_applied_action_and_who_applied_it() -> None:
    cfg = cartpole_config(True)
    estimate, report = load_or_estimate(cfg.task, cfg.supervisor)
    guide = resolve_guide(cfg.task)
    rule = TakeoverRule(report.takeover_margin, cfg.supervisor.release_margin)
    supervisor = GuideSupervisor(estimate, guide, rule)

    class Reckless:
        """Pushes the cart one way at full force: the guide must step in."""

        def act(self, obs: np.ndarray, goal: np.ndarray) -> np.ndarray:
            return np.ones((len(obs), 1), np.float32)

    reset_seed, _ = episode_seeds(0, 0)
    episode = run_episode(
        GymTask(cfg.task), Reckless(), episode_id=0, reset_seed=reset_seed, supervisor=supervisor
    )
    acted = episode.guide_acted
    assert acted.any() and not acted.all()
    np.testing.assert_array_equal(episode.actions[~acted], 1.0)  # the learner's, let through
    guide_actions = guide.act(episode.obs[:-1][acted], episode.desired_goal[acted])
    np.testing.assert_allclose(episode.actions[acted], guide_actions)  # the guide's, applied
    # A takeover happens where the margin fell below the takeover margin.
    first = int(np.argmax(episode.takeover))
    assert episode.margin[first] < rule.takeover_margin
    assert not episode.violated
    # The estimator's margin is recorded for every step.
    assert np.all(np.isfinite(episode.margin))


def test_resumed_supervised_run_keeps_its_own_estimate(tmp_path: Path) -> None:
    run = tmp_path / "run"
    cfg = cartpole_config(True).with_overrides({"steps": 200})
    trainer, _ = start_run(run, cfg)
    trainer.train()
    trainer.close()
    stored = (run / "roa.json").read_text()
    (tmp_path / "cache").rename(tmp_path / "cache-gone")  # the resume must not need the cache
    trainer, resumed = start_run(run, resume=True, overrides={"steps": 400})
    try:
        trainer.train()
    finally:
        trainer.close()
    assert resumed and (run / "roa.json").read_text() == stored
    assert rows(run, "train")[-1]["env_steps"] == 400
    assert not (tmp_path / "cache").exists()


def test_supervisor_on_a_task_without_a_model_is_refused_before_anything_is_written(
    tmp_path: Path,
) -> None:
    # FetchReach: no symbolic model (and a supervised run naming no estimator gets 'risk')
    cfg = tiny_config(**{"supervisor.enabled": True, "supervisor.estimator": "model"})
    with pytest.raises(NoModelError, match="no symbolic model"):
        start_run(tmp_path / "run", cfg)
    assert not (tmp_path / "run").exists()


def test_margins_are_validated_when_the_config_is_built() -> None:
    with pytest.raises(ConfigError, match="takeover_margin must be below release_margin"):
        tiny_config(**{"supervisor.takeover_margin": 0.9, "supervisor.release_margin": 0.5})


@pytest.mark.parametrize(
    ("settings", "message"),
    [
        (
            {"supervisor.estimator": "classifier", "supervisor.judge": "action"},
            "the classifier estimate cannot judge actions",
        ),
        (
            {"supervisor.lookahead": 0, "supervisor.judge": "action"},
            "the level set alone \\(lookahead 0\\) cannot judge actions",
        ),
        ({"supervisor.lookahead": -1}, "lookahead"),
    ],
)
def test_what_the_rule_judges_is_checked_when_the_config_is_built(settings, message) -> None:
    with pytest.raises(ConfigError, match=message):
        tiny_config(task="CartPoleGoal-v0", **settings)


def test_by_default_the_looked_ahead_estimate_judges_actions_and_level_sets_states() -> None:
    assert cartpole_config(True).supervisor.judges_action
    assert (
        not cartpole_config(True)
        .with_overrides({"supervisor.lookahead": 0})
        .supervisor.judges_action
    )
    value = tiny_config(**{"supervisor.estimator": "value"}).supervisor
    assert not value.judges_action
    assert value.model_copy(update={"judge": "action"}).judges_action
