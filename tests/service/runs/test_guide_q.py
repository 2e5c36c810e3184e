"""Q^G: fitted by policy evaluation of the guide, cached, reported, used by qfilter."""

import numpy as np
import pytest
import torch

from agent.guide_q import value_horizon
from agent.learner import Learner
from controllers.guides import Guide, resolve_guide
from controllers.tasks import GymTask
from service.runs.compose import start_run
from service.runs.guide_q_store import GuideQReport, cache_key, load_or_fit
from tests.conftest import tiny_config

QG_TINY = {"guidance.qg_collect_steps": 1000, "guidance.qg_gradient_steps": 1500}


@pytest.fixture
def cache(tmp_path, monkeypatch):
    monkeypatch.setenv("SHEPHERD_CACHE", str(tmp_path / "cache"))
    return tmp_path / "cache"


def test_guide_q_is_cached_by_what_it_depends_on(cache):
    cfg = tiny_config(method="qfilter", **QG_TINY)
    task = GymTask(cfg.task)
    shape, guide = task.info().shape, resolve_guide(cfg.task)
    first, report = load_or_fit(cfg, task, shape, guide)
    assert report.cache == "miss" and report.env_steps >= 1000
    assert report.gather_seconds >= 0 and report.fit_seconds > 0
    again, report2 = load_or_fit(cfg, task, shape, guide)
    assert report2.cache == "hit"
    for a, b in zip(first.critic.parameters(), again.critic.parameters(), strict=True):
        assert torch.equal(a, b)
    # a report stored before the returns ran past the time limit is brought up to date
    (stored_path,) = (cache / "guide_q").glob("*.pt")
    stored = torch.load(stored_path, weights_only=False)
    stored["report"] = {k: v for k, v in stored["report"].items() if k != "v0_horizon"}
    torch.save(stored, stored_path)
    _, report3 = load_or_fit(cfg, task, shape, guide)
    assert report3.cache == "hit" and report3.v0_horizon == 228
    assert torch.load(stored_path, weights_only=False)["report"]["v0_horizon"] == 228
    other_seed = cfg.with_overrides({"seed": 1})
    assert cache_key(other_seed, guide) != cache_key(cfg, guide)
    assert len(list((cache / "guide_q").glob("*.pt"))) == 1


def test_guide_q_predicts_the_guides_returns_on_reach(cache):
    """FetchReach's guide succeeds in a few steps: V^G(s0) must come out near its
    Monte-Carlo discounted return, and rank the test pairs alike."""
    cfg = tiny_config(method="qfilter", **{**QG_TINY, "schedule.test_set_size": 20})
    task = GymTask(cfg.task)
    _, report = load_or_fit(cfg, task, task.info().shape, resolve_guide(cfg.task))
    assert report.guide_test_success == 1.0
    assert abs(report.quality.mean_error) < 2.0
    assert -10.0 < report.quality.predicted_mean < 0.0
    assert report.v0_horizon == 228 and report.quality_seconds >= 0


def test_value_horizon_leaves_out_less_than_the_tolerance():
    # 0.98^228 / 0.02 = 0.499 <= 0.5 < 0.98^227 / 0.02 = 0.510
    assert value_horizon(0.98) == 228
    assert value_horizon(0.5, reward_bound=1.0, tol=0.5) == 2  # 0.5^2 / 0.5 = 0.5
    assert value_horizon(0.98, reward_bound=2.0) == 263  # twice the reward, twice the tail
    with pytest.raises(ValueError, match="gamma"):
        value_horizon(1.0)


def test_the_guides_returns_run_past_the_time_limit(cache):
    """Q^G's TD targets bootstrap through FetchReach's 50-step limit, so V^G(s0) of a guide
    that never reaches the goal is -1/(1-gamma) = -50, not the -31.8 of 50 steps. The
    report's returns must cover the horizon Q^G predicts, or it shows a bias Q^G lacks."""
    cfg = tiny_config(method="qfilter", **{**QG_TINY, "schedule.test_set_size": 5})
    task = GymTask(cfg.task)
    still = Guide("still", lambda obs, goal: np.zeros((len(obs), 4), np.float32))
    _, report = load_or_fit(cfg, task, task.info().shape, still)
    assert report.guide_test_success == 0.0
    # every pair unsolved for 228 steps: -(1 - 0.98^228) / 0.02 = -49.5
    assert report.quality.actual_mean == pytest.approx(-(1 - 0.98**228) / 0.02, abs=1e-3)
    assert GymTask(cfg.task).env.spec.max_episode_steps == 50  # the task itself is unchanged


def test_qfilter_learner_starts_from_q_g_and_filters_with_it(cache):
    cfg = tiny_config(method="qfilter", **QG_TINY)
    task = GymTask(cfg.task)
    shape, guide = task.info().shape, resolve_guide(cfg.task)
    qg, _ = load_or_fit(cfg, task, shape, guide)
    learner = Learner(cfg, shape, guide, qg)
    for a, b in zip(learner.td3.critic.parameters(), qg.critic.parameters(), strict=True):
        assert torch.equal(a, b)
    np.testing.assert_array_equal(learner.obs_norm.mean, qg.obs_norm.mean)
    ablation = Learner(
        cfg.with_overrides({"guidance.init_critic_from_qg": False}), shape, guide, qg
    )
    assert not torch.equal(ablation.td3.critic.weights[0], qg.critic.weights[0])
    with pytest.raises(ValueError, match="needs Q"):
        Learner(cfg, shape, guide)


def test_qfilter_run_logs_the_filter_and_the_ablation_switches_it_off(tmp_path, cache):
    cfg = tiny_config(method="qfilter", **QG_TINY)
    trainer, _ = start_run(tmp_path / "q", cfg)
    trainer.train()
    rows = [r for r in trainer.run.read_metrics() if r["kind"] == "train" and r["gradient_steps"]]
    assert all(0.0 <= r["qfilter_fraction"] <= 1.0 and "q_guide_mean" in r for r in rows)
    assert (tmp_path / "q" / "guide_q.pt").exists() and (tmp_path / "q" / "guide_q.json").exists()
    no_bc = cfg.with_overrides({"guidance.bc_term": False})
    trainer, _ = start_run(tmp_path / "no-bc", no_bc)
    trainer.train()
    rows = [r for r in trainer.run.read_metrics() if r["kind"] == "train" and r["gradient_steps"]]
    assert all("bc_loss" not in r and r["bc_weight"] == 0.0 for r in rows)


def test_a_qfilter_min_run_starts_from_q_g_and_logs_its_filter(tmp_path, cache):
    cfg = tiny_config(method="qfilter-min", **QG_TINY)
    trainer, _ = start_run(tmp_path / "min", cfg)
    learner = trainer.learner
    assert learner.guide_q is not None
    for a, b in zip(
        learner.td3.critic.parameters(), learner.guide_q.critic.parameters(), strict=True
    ):
        assert torch.equal(a, b)
    trainer.train()
    rows = [r for r in trainer.run.read_metrics() if r["kind"] == "train" and r["gradient_steps"]]
    assert rows and all(0.0 <= r["qfilter_fraction"] <= 1.0 and "q_guide_mean" in r for r in rows)
    assert all(r["bc_weight"] == 2.0 for r in rows)
    assert (tmp_path / "min" / "guide_q.pt").exists()


def test_a_resumed_qfilter_run_uses_its_own_copy_of_q_g(tmp_path, cache):
    from tests.service.runs.test_jobs import learning_rows, train_until_killed

    cfg = tiny_config(method="qfilter", **QG_TINY)
    full, _ = start_run(tmp_path / "full", cfg)
    full.train()

    train_until_killed(start_run(tmp_path / "part", cfg)[0], 300)
    for stored in (cache / "guide_q").glob("*.pt"):
        stored.unlink()  # the resume must not need the cache
    resumed, _ = start_run(tmp_path / "part", resume=True)
    resumed.train()
    assert learning_rows(tmp_path / "part") == learning_rows(tmp_path / "full")


def test_the_report_keeps_guide_q_json_as_it_was_and_describes_itself():
    stored = {
        "env_steps": 1000,
        "gather_seconds": 1.3,
        "fit_seconds": 12.4,
        "quality_seconds": 0.7,
        "final_loss": 0.0123,
        "guide_test_success": 1.0,
        "v0_horizon": 228,
        "v0_mean_error": -0.31,
        "v0_mean_abs_error": 0.5,
        "v0_correlation": 0.97,
        "v0_predicted_mean": -4.2,
        "v0_actual_mean": -3.9,
        "cache": "miss",
        "cache_path": "/cache/guide_q/k.pt",
    }
    report = GuideQReport.from_json(stored)
    assert list(report.to_json().items()) == list(stored.items())
    assert report.describe() == (
        "Q^G (miss): fitted on 1000 guide env steps in 14 s (not counted in the run's env "
        "steps); V^G(s0) error -0.31, correlation 0.97 with the guide's discounted returns "
        "over 228 steps"
    )
    # Stored before the quality was timed and the returns ran past the time limit.
    older = {k: v for k, v in stored.items() if k not in ("quality_seconds", "v0_horizon")}
    older_report = GuideQReport.from_json(older)
    assert older_report.describe() == report.describe().removesuffix(" over 228 steps")
    assert "quality_seconds" not in older_report.to_json()
