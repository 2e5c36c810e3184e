"""The simulator lookahead on simulator workers: real Zenoh on loopback, a real worker
process, real MuJoCo. Its spec is its horizon alone; the worker looks ahead in its own
environment and supervises exactly as local collection does."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from agent.config import ExplorationConfig
from agent.policy import PolicySnapshot
from controllers.guides import resolve_guide
from controllers.tasks import GymTask
from service.runs.collection import LocalCollector, ProcessCollector
from service.transport.checks import EpisodeDims
from service.transport.collector import WorkerOptions, ZenohCollector
from service.transport.supervisor_spec import build_supervisor, spec_of
from service.transport.wire import ProtocolError, decode, encode
from supervisor.simulator_lookahead import SimulatorEstimate
from supervisor.takeover import GuideSupervisor, TakeoverRule
from tests.service.transport.test_protocol import JOB, SECRET, resign
from tests.service.transport.test_zenoh_supervisor import (
    WORK_KEY,
    assert_same_supervised,
    assign,
    untrained_policy,
)

TASK = "FetchPush-v4"


def simulator_supervisor(horizon: int = 5) -> GuideSupervisor:
    guide = resolve_guide(TASK)
    return GuideSupervisor(SimulatorEstimate(guide, horizon), guide, TakeoverRule(0.0, 0.8, True))


def heading_out() -> PolicySnapshot:
    """An untrained actor whose output is pinned near +1 in x: with the exploration noise
    it drives the gripper steadily out of its workspace, as untrained actors often do
    (the tiny untrained one alone barely moves)."""
    snapshot = untrained_policy(TASK)
    bias = snapshot.weights[-1].copy()
    bias[0] += 3.0
    return dataclasses.replace(snapshot, weights=(*snapshot.weights[:-1], bias))


def test_a_worker_rebuilds_the_lookahead_and_supervises_as_local_collection(tmp_path):
    task = GymTask(TASK)
    shape = task.info().shape
    policy, supervisor = heading_out(), simulator_supervisor()
    local = LocalCollector(task, 3, ExplorationConfig(), 2, supervisor, True)
    local_train, local_eval = local.collect(policy, 10, 100), local.evaluate(policy)
    z = ZenohCollector(
        TASK,
        3,
        ExplorationConfig(),
        EpisodeDims(shape.obs_dim, shape.goal_dim, shape.act_dim),
        WorkerOptions(local=1, timeout_s=60),
        test_set_size=2,
        work_dir=tmp_path,
        supervisor=spec_of(supervisor, TASK),
        supervise_evaluation=True,
    )
    try:
        train, evaluation = z.collect(policy, 10, 100), z.evaluate(policy)
        report = z.report()
    finally:
        z.close()
    assert report.rejected == {} and report.lost_workers == {}
    assert_same_supervised(train, local_train)
    assert_same_supervised(evaluation, local_eval)
    # The guide brings the gripper back and hands back, again and again.
    acted = np.concatenate([e.guide_acted for e in train + evaluation])
    assert acted.any() and not acted.all()
    assert any(e.takeover.any() for e in train)


def test_the_overlapped_collectors_child_looks_ahead_in_its_own_environment():
    """The supervisor travels to the child by pickle, without the parent's environment;
    the child's episode loop hands it the child's."""
    policy, supervisor = heading_out(), simulator_supervisor()
    estimate = supervisor.estimate
    assert isinstance(estimate, SimulatorEstimate)
    local = LocalCollector(GymTask(TASK), 3, ExplorationConfig(), 2, supervisor, True)
    expected = local.collect(policy, 10, 100)
    assert estimate.task is not None  # the local loop handed it its environment
    child = ProcessCollector(TASK, 3, ExplorationConfig(), 2, supervisor=supervisor)
    try:
        got = child.collect(policy, 10, 100)
    finally:
        child.close()
    assert_same_supervised(got, expected)
    assert any(e.takeover.any() for e in got)


def test_a_simulator_spec_is_its_horizon_and_round_trips():
    supervisor = simulator_supervisor(7)
    spec = spec_of(supervisor, TASK)
    assert spec.estimator == "simulator" and spec.fields == {"horizon": 7}
    assert spec.arrays == {} and spec.judge_action
    got = decode(WORK_KEY, SECRET, JOB, encode(WORK_KEY, SECRET, JOB, assign(spec, spec.digest())))
    assert got.supervisor == spec and got.supervisor.digest() == spec.digest()
    rebuilt = build_supervisor(got.supervisor, TASK)
    assert rebuilt.rule == supervisor.rule
    assert isinstance(rebuilt.estimate, SimulatorEstimate) and rebuilt.estimate.horizon == 7
    assert rebuilt.estimate.guide == supervisor.guide
    assert dataclasses.replace(spec, fields={"horizon": 8}).digest() != spec.digest()


def _edit(field, value):
    def edit(h):
        h["supervisor"][field] = value

    return edit


@pytest.mark.parametrize(
    ("edit", "message"),
    [
        (_edit("horizon", -1), "horizon is not an integer in \\[0, 1000\\]: -1"),
        (_edit("horizon", 1001), "horizon is not an integer in \\[0, 1000\\]: 1001"),
        (_edit("horizon", 2.5), "horizon is not an integer"),
        (_edit("horizon", True), "horizon is not an integer"),
        (_edit("horizon", "5"), "horizon is not an integer"),
        (_edit("eps", 0.5), "are not those of a 'simulator' spec"),
    ],
)
def test_a_malformed_simulator_spec_is_refused_and_named(edit, message):
    spec = spec_of(simulator_supervisor(), TASK)
    good = encode(WORK_KEY, SECRET, JOB, assign(spec, spec.digest()))
    with pytest.raises(ProtocolError, match=message) as info:
        decode(WORK_KEY, SECRET, JOB, resign(good, edit, key=WORK_KEY))
    assert info.value.reason == "invalid"


def test_a_simulator_spec_with_arrays_is_refused():
    spec = spec_of(simulator_supervisor(), TASK)
    bad = dataclasses.replace(spec, arrays={"w0": np.zeros((2, 2))})
    with pytest.raises(ProtocolError, match="a 'simulator' spec carries no arrays"):
        decode(WORK_KEY, SECRET, JOB, encode(WORK_KEY, SECRET, JOB, assign(bad)))
