"""The risk critic on simulator workers: real Zenoh on loopback, a real worker process, real
MuJoCo. The spec travels as raw arrays, the worker rebuilds the same critic and supervises
exactly as local collection does, and a spec that does not fit is refused on receipt."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from agent.config import ExplorationConfig
from controllers.guides import resolve_guide
from controllers.tasks import GymTask
from service.runs.collection import LocalCollector
from service.transport.checks import EpisodeDims
from service.transport.collector import WorkerOptions, ZenohCollector
from service.transport.supervisor_spec import build_supervisor, spec_of
from service.transport.wire import ProtocolError, decode, encode
from supervisor.risk_critic import RiskEstimate, RiskNet
from supervisor.takeover import GuideSupervisor, TakeoverRule
from tests.service.transport.test_protocol import JOB, SECRET, resign
from tests.service.transport.test_zenoh_supervisor import (
    WORK_KEY,
    assert_same_supervised,
    assign,
    collect_both,
    untrained_policy,
)

TASK = "FetchReach-v4"


def risk_supervisor() -> GuideSupervisor:
    """A hand-built critic on FetchReach whose risk grows with the gripper's x and the
    action's x: it means nothing about safety, but its values lie on both sides of eps and
    of the release level on the states a round visits."""
    probe = LocalCollector(GymTask(TASK), 3, ExplorationConfig()).collect(
        untrained_policy(TASK), 10, 100
    )
    x = np.concatenate([np.concatenate([e.obs[:-1], e.desired_goal, e.actions], -1) for e in probe])
    mean, std = x.mean(0), np.maximum(x.std(0), 0.01)
    w = np.zeros((2, x.shape[1], 1))
    w[:, 0, 0] = 2.0  # the gripper's x, standardised
    w[:, 13, 0] = 1.0  # the action's x (after 10 of observation and 3 of goal)
    b = np.array([0.0, -0.5]).reshape(2, 1, 1)
    estimate = RiskEstimate(RiskNet(mean, std, (w,), (b,)), resolve_guide(TASK), eps=0.6)
    return GuideSupervisor(estimate, resolve_guide(TASK), TakeoverRule(0.0, 0.4, True))


def test_a_worker_rebuilds_the_risk_critic_and_supervises_as_local_collection(tmp_path):
    supervisor = risk_supervisor()
    (train, evaluation), (local_train, local_eval) = collect_both(
        TASK, supervisor, True, tmp_path, min_steps=100, test_set_size=2
    )
    assert_same_supervised(train, local_train)
    assert_same_supervised(evaluation, local_eval)
    acted = np.concatenate([e.guide_acted for e in train + evaluation])
    assert acted.any() and not acted.all()
    assert any(e.takeover.any() for e in train)


def test_a_risk_spec_travels_as_raw_arrays_and_rebuilds_the_same_risks():
    supervisor = risk_supervisor()
    spec = spec_of(supervisor, TASK)
    assert spec.estimator == "risk" and spec.fields == {"eps": 0.6} and spec.judge_action
    frame = encode(WORK_KEY, SECRET, JOB, assign(spec, spec.digest()))
    assert spec.arrays["w0"].tobytes() in frame
    got = decode(WORK_KEY, SECRET, JOB, frame)
    assert got.supervisor is not None and got.supervisor.digest() == spec.digest()
    rebuilt = build_supervisor(got.supervisor, TASK)
    assert rebuilt.rule == supervisor.rule
    ours, theirs = supervisor.estimate, rebuilt.estimate
    assert isinstance(theirs, RiskEstimate) and isinstance(ours, RiskEstimate)
    rng = np.random.default_rng(0)
    obs, goal = rng.standard_normal((32, 10)), rng.standard_normal((32, 3))
    action = rng.uniform(-1, 1, (32, 4))
    np.testing.assert_array_equal(theirs.margin(obs, goal), ours.margin(obs, goal))
    np.testing.assert_array_equal(
        theirs.margin_after(obs, goal, action), ours.margin_after(obs, goal, action)
    )
    # Other weights (an online update) or another eps are another supervisor.
    arrays = {**spec.arrays, "b0": spec.arrays["b0"] + 0.1}
    assert dataclasses.replace(spec, arrays=arrays).digest() != spec.digest()
    assert dataclasses.replace(spec, fields={"eps": 0.5}).digest() != spec.digest()


def _edit(field, value):
    def edit(h):
        h["supervisor"][field] = value

    return edit


def test_a_malformed_risk_spec_is_refused_and_named():
    spec = spec_of(risk_supervisor(), TASK)
    good = encode(WORK_KEY, SECRET, JOB, assign(spec, spec.digest()))
    header_cases = [
        (_edit("eps", 1.0), "eps 1.0 is not a probability in \\(0, 1\\)"),
        (_edit("eps", "0.5"), "eps is not a finite number"),
        (_edit("threshold", 0.5), "are not those of a 'risk' spec"),
    ]
    for edit, message in header_cases:
        with pytest.raises(ProtocolError, match=message) as info:
            decode(WORK_KEY, SECRET, JOB, resign(good, edit, key=WORK_KEY))
        assert info.value.reason == "invalid"
    arrays = spec.arrays
    array_cases = [
        ({k: v for k, v in arrays.items() if k != "mean"}, "missing \\['mean'\\]"),
        ({**arrays, "w0": arrays["w0"][:, :-1]}, "layer 0 has shapes"),
        ({**arrays, "w0": arrays["w0"].astype(np.int64)}, "'w0' is not finite floats"),
        ({**arrays, "std": np.zeros_like(arrays["std"])}, "std is not positive"),
    ]
    for bad, message in array_cases:
        frame = encode(WORK_KEY, SECRET, JOB, assign(dataclasses.replace(spec, arrays=bad)))
        with pytest.raises(ProtocolError, match=message):
            decode(WORK_KEY, SECRET, JOB, frame)


def test_online_updates_reach_a_worker_with_the_next_round(tmp_path):
    """A round on the worker after ``update_supervisor`` runs under the new weights: it
    equals local collection with them, and differs from the same round under the old."""
    task = GymTask(TASK)
    shape = task.info().shape
    snapshot = untrained_policy(TASK)
    supervisor = risk_supervisor()
    estimate = supervisor.estimate
    assert isinstance(estimate, RiskEstimate)
    old_net = estimate.net
    # A more cautious critic: every risk higher, as an update after violations makes it.
    raised = RiskNet(
        old_net.mean, old_net.std, old_net.weights, tuple(b + 1.0 for b in old_net.biases)
    )
    local = LocalCollector(task, 3, ExplorationConfig(), 2, supervisor, True)
    expected_first = local.collect(snapshot, 10, 100)
    estimate.net = raised
    expected_second = local.collect(snapshot, 20, 100)
    estimate.net = old_net
    under_old = local.collect(snapshot, 20, 100)
    z = ZenohCollector(
        TASK,
        3,
        ExplorationConfig(),
        EpisodeDims(shape.obs_dim, shape.goal_dim, shape.act_dim),
        WorkerOptions(local=1, timeout_s=60),
        test_set_size=2,
        work_dir=tmp_path,
        supervisor=spec_of(supervisor, TASK),
    )
    try:
        first = z.collect(snapshot, 10, 100)
        estimate.net = raised
        z.update_supervisor(spec_of(supervisor, TASK))
        second = z.collect(snapshot, 20, 100)
        report = z.report()
    finally:
        z.close()
    assert report.rejected == {} and report.lost_workers == {}
    assert_same_supervised(first, expected_first)
    assert_same_supervised(second, expected_second)
    acted = [np.concatenate([e.guide_acted for e in eps]) for eps in (second, under_old)]
    assert acted[0].sum() > acted[1].sum()
