"""The simulator lookahead as the supervisor's estimate, on real Fetch environments: the
takeover decision on hand-built cases, exact restoration, a supervised run, the settings."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from agent.config import ExplorationConfig
from agent.episode import Episode
from agent.rollout import episode_seeds, run_episode
from controllers.guides import resolve_guide
from controllers.tasks import GymTask
from service.runs.compose import start_run
from supervisor.estimators import precheck, roa_report
from supervisor.estimators.simulator import SimulatorReport, SimulatorSupervisorConfig
from supervisor.lyapunov import EstimateError
from supervisor.simulator_lookahead import SimulatorEstimate, margin_of
from supervisor.takeover import GuideSupervisor, TakeoverRule
from tests.conftest import tiny_config
from tests.service.transport.test_zenoh_supervisor import untrained_policy

PUSH = "FetchPush-v4"
PUSH_GUIDE = resolve_guide(PUSH)
OFF_THE_TABLE = 4
"""A reset seed of FetchPush whose block the pusher below drives off the table's far edge,
at step 18 (its first unsafe step: the block and then the gripper following it down)."""
OFF_AT = 18


class Pusher:
    """The Push guide, told to push the block to a goal past the table's far edge (x 1.85;
    the table ends at 1.55): what a learner that has learnt to push, but not where, does."""

    def act(self, obs: np.ndarray, goal: np.ndarray) -> np.ndarray:
        off_table = obs[:, 3:6].copy()
        off_table[:, 0] = 1.85
        return PUSH_GUIDE.act(obs, off_table)


def supervisor(horizon: int, takeover_margin: float = 0.0) -> GuideSupervisor:
    estimate = SimulatorEstimate(PUSH_GUIDE, horizon)
    return GuideSupervisor(estimate, PUSH_GUIDE, TakeoverRule(takeover_margin, 0.8, True))


def pushed_to(task: GymTask, steps: int) -> tuple[np.ndarray, np.ndarray]:
    """The state after ``steps`` of the pusher from the seed, unsupervised: ``(obs, goal)``."""
    obs, _, goal = task.reset(OFF_THE_TABLE)
    for _ in range(steps):
        step = task.step(Pusher().act(obs[None], goal[None])[0])
        obs, goal = step.obs, step.desired_goal
    return obs, goal


def decide(task: GymTask, sup: GuideSupervisor, obs, goal, action):
    sup.reset()
    sup.estimate.use_env(task)  # type: ignore[attr-defined]
    return sup.decide(obs, goal, np.asarray(action, np.float32))


def test_the_pushers_episode_goes_off_the_table_where_the_cases_below_assume():
    e = run_episode(GymTask(PUSH), Pusher(), episode_id=0, reset_seed=OFF_THE_TABLE)
    assert int(np.flatnonzero(e.unsafe)[0]) == OFF_AT
    names = e.unsafe_names.split(";")
    assert e.unsafe_by[OFF_AT, names.index("object off the table")]


def test_an_action_that_drives_the_block_off_the_table_within_the_horizon_is_taken_over():
    task = GymTask(PUSH)
    obs, goal = pushed_to(task, 11)
    push = Pusher().act(obs[None], goal[None])[0]
    # Pushing on, then the guide: the block goes over the edge 9 steps on (step 19).
    d = decide(task, supervisor(10), obs, goal, push)
    assert d.guide_acted and d.takeover
    assert d.margin == pytest.approx(margin_of(9, 10)) and d.margin < 0
    np.testing.assert_array_equal(d.action, PUSH_GUIDE.act(obs[None], goal[None])[0])
    # With 3 guide steps the lookahead ends before the fall: let through.
    short = decide(task, supervisor(3), obs, goal, push)
    assert not short.guide_acted and short.margin == 1.0
    # The environment is where it was: judging moved nothing.
    np.testing.assert_array_equal(task.step(push).obs, pushed_to(GymTask(PUSH), 12)[0])


def test_a_safe_action_is_let_through():
    task = GymTask(PUSH)
    obs, goal = pushed_to(task, 0)
    for action in (
        Pusher().act(obs[None], goal[None])[0],
        np.zeros(4),
        PUSH_GUIDE.act(obs[None], goal[None])[0],
    ):
        d = decide(task, supervisor(10), obs, goal, action)
        assert not d.guide_acted and not d.takeover and d.margin == 1.0
        np.testing.assert_array_equal(d.action, np.asarray(action, np.float32))


def test_supervised_the_pusher_keeps_the_block_on_the_table_and_gets_control_back():
    task = GymTask(PUSH)
    sup = supervisor(10)
    e = run_episode(task, Pusher(), episode_id=0, reset_seed=OFF_THE_TABLE, supervisor=sup)
    assert not e.unsafe.any()
    assert e.takeover.sum() >= 2  # taken over, handed back (hysteresis), taken over again
    assert not e.guide_acted.all() and e.guide_acted[OFF_AT - 8 : OFF_AT].any()
    estimate = sup.estimate
    assert isinstance(estimate, SimulatorEstimate)
    assert estimate.lookahead_steps > len(e)  # every step looked ahead, most 11 steps


def assert_same_path(got: Episode, expected: Episode) -> None:
    for name in ("obs", "achieved_goal", "desired_goal", "actions", "rewards", "unsafe"):
        np.testing.assert_array_equal(getattr(got, name), getattr(expected, name), err_msg=name)
    assert got.success == expected.success


@pytest.mark.parametrize("env_id", [PUSH, "FetchPickAndPlace-v4"])
def test_a_supervisor_that_never_takes_over_leaves_every_observation_bit_identical(env_id):
    """Margins never fall below -1: a takeover margin of -2 keeps the learner in control,
    while every step is still looked ahead (FetchPickAndPlace's gripper is not blocked, so
    its step has no forward pass after it: the mocap control reads last step's body
    positions, which a restore of the integration state alone would recompute)."""
    task = GymTask(env_id)
    guide = resolve_guide(env_id)
    sup = GuideSupervisor(SimulatorEstimate(guide, 10), guide, TakeoverRule(-2.0, 0.8, True))
    actor = Pusher() if env_id == PUSH else untrained_policy(env_id)
    exploration = ExplorationConfig()
    for episode_id in (0, 1):
        seed, rng = episode_seeds(OFF_THE_TABLE, episode_id)
        seed = OFF_THE_TABLE if env_id == PUSH and episode_id == 0 else seed
        bare = run_episode(
            task, actor, episode_id=episode_id, reset_seed=seed, exploration=exploration, rng=rng
        )
        _, rng = episode_seeds(OFF_THE_TABLE, episode_id)
        watched = run_episode(
            task,
            actor,
            episode_id=episode_id,
            reset_seed=seed,
            exploration=exploration,
            rng=rng,
            supervisor=sup,
        )
        assert_same_path(watched, bare)
        assert not watched.guide_acted.any()
        if env_id == PUSH and episode_id == 0:
            assert bare.unsafe.any() and (watched.margin < 0).sum() >= 10  # it saw them coming


def test_settings_refusals_and_report():
    cfg = tiny_config(
        task=PUSH, **{"supervisor.enabled": True, "supervisor.estimator": "simulator"}
    )
    sc = cfg.supervisor
    assert isinstance(sc, SimulatorSupervisorConfig) and sc.judges_action
    with pytest.raises(ValueError, match="simulator_horizon"):
        tiny_config(**{"supervisor.estimator": "simulator", "supervisor.simulator_horizon": -1})
    with pytest.raises(EstimateError, match="'Pendulum-v1' has no MuJoCo model"):
        precheck("simulator", "Pendulum-v1")
    precheck("simulator", PUSH)
    with pytest.raises(ValueError, match="not in a list"):
        SimulatorEstimate(PUSH_GUIDE, 3).use_env([])  # type: ignore[arg-type]
    with pytest.raises(RuntimeError, match="inside an episode only"):
        SimulatorEstimate(PUSH_GUIDE, 3).margin(np.zeros((1, 25)), np.zeros((1, 3)))
    report = roa_report({"estimator": "simulator", "report": {"horizon": 7}})
    assert isinstance(report, SimulatorReport) and report.to_json()["report"] == {"horizon": 7}
    assert "then the guide for 7 steps" in report.describe()


def test_a_short_supervised_run_keeps_its_report_and_counts_takeovers(tmp_path: Path, monkeypatch):
    monkeypatch.setenv("SHEPHERD_CACHE", str(tmp_path / "cache"))
    cfg = tiny_config(
        task=PUSH,
        steps=200,
        **{
            "supervisor.enabled": True,
            "supervisor.estimator": "simulator",
            "supervisor.simulator_horizon": 5,
            "schedule.eval_every": 200,
            "schedule.test_set_size": 2,
        },
    )
    trainer, _ = start_run(tmp_path / "run", cfg)
    try:
        trainer.train()
    finally:
        trainer.close()
    report = roa_report(json.loads((tmp_path / "run" / "roa.json").read_text()))
    assert report == SimulatorReport(5)
    lines = (tmp_path / "run" / "metrics.jsonl").read_text().splitlines()
    train = [r for r in map(json.loads, lines) if r["kind"] == "train"]
    # An untrained actor with noise drives the gripper out of its workspace: the guide acts.
    assert sum(r["takeover_fraction"] for r in train) > 0
