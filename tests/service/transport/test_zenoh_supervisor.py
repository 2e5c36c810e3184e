"""The supervisor on simulator workers: real Zenoh on loopback, real worker processes, real
MuJoCo. Workers rebuild the learner's supervisor from its description and return exactly
the episodes of local collection; a spec that does not fit is refused on receipt."""

from __future__ import annotations

import dataclasses
import json
from collections.abc import Iterator
from pathlib import Path

import numpy as np
import pytest
import torch

from agent.config import ExplorationConfig
from agent.guide_q import GuideQ
from agent.learner import Learner
from agent.policy import PolicySnapshot
from clients.cli import main
from clients.worker import Worker
from controllers.guides import resolve_guide
from controllers.tasks import GymTask
from service.runs.collection import LocalCollector
from service.runs.roa_store import load_or_estimate
from service.transport.checks import EpisodeDims
from service.transport.collector import WorkerOptions, ZenohCollector, free_port
from service.transport.keys import JobKeys, JobToken, zenoh_config
from service.transport.messages import Assign, EpisodeResult
from service.transport.supervisor_spec import SupervisorSpec, build_supervisor, spec_of
from service.transport.wire import ProtocolError, decode, encode
from supervisor.classifier_estimate import ClassifierEstimate, ClassifierSettings, fit_classifier
from supervisor.estimate import LevelSetEstimate
from supervisor.models import model_problem
from supervisor.predicted import PredictedLevelSet
from supervisor.takeover import GuideSupervisor, TakeoverRule
from supervisor.value_estimate import ValueEstimate
from tests.conftest import tiny_config
from tests.service.transport.test_protocol import (
    JOB,
    SECRET,
    assert_same_episode,
    episode,
    policy,
    resign,
)

CARTPOLE = "CartPoleGoal-v0"
# Small estimator settings, as in tests/supervisor: the point is the loop, not the estimate.
FAST = {
    "supervisor.starts": 4,
    "supervisor.check_samples": 30,
    "supervisor.conservatism_samples": 30,
}
WORK_KEY = JobKeys(JOB).work("w0")


@pytest.fixture(scope="module", autouse=True)
def own_cache(tmp_path_factory: pytest.TempPathFactory) -> Iterator[None]:
    """One RoA estimate for the whole module, in a cache of its own."""
    with pytest.MonkeyPatch.context() as mp:
        mp.setenv("SHEPHERD_CACHE", str(tmp_path_factory.mktemp("cache")))
        yield


@pytest.fixture(scope="module")
def level_set_supervisor() -> GuideSupervisor:
    """The supervisor of a supervised CartPoleGoal run, built as ``service.runs.compose`` does."""
    cfg = tiny_config(task=CARTPOLE, **{"supervisor.enabled": True}, **FAST)
    estimate, report = load_or_estimate(CARTPOLE, cfg.supervisor)
    rule = TakeoverRule(report.takeover_margin, cfg.supervisor.release_margin)
    return GuideSupervisor(estimate, resolve_guide(CARTPOLE), rule)


@pytest.fixture(scope="module")
def predicted_supervisor(level_set_supervisor: GuideSupervisor) -> GuideSupervisor:
    """The same level set looked ahead on the model, judging actions (the default)."""
    level_set = level_set_supervisor.estimate
    assert isinstance(level_set, LevelSetEstimate)
    estimate = PredictedLevelSet.of(model_problem(CARTPOLE), level_set, 100)
    rule = TakeoverRule(0.1, 0.8, judge_action=True)
    return GuideSupervisor(estimate, resolve_guide(CARTPOLE), rule)


def untrained_policy(task_id: str) -> PolicySnapshot:
    return Learner(tiny_config(task=task_id), GymTask(task_id).info().shape).snapshot()


def value_supervisor() -> GuideSupervisor:
    """A value estimate on FetchReach with an unfitted Q^G: its margins are arbitrary, but
    they are margins, and the point is that workers compute the same ones."""
    task = GymTask("FetchReach-v4")
    torch.manual_seed(0)
    qg = GuideQ.empty(tiny_config(), task.info().shape)
    guide = resolve_guide("FetchReach-v4")
    # Threshold and top among the values of the states the test's round visits without a
    # supervisor, so that the guide takes over in some steps and hands back in others.
    probe = LocalCollector(task, 3, ExplorationConfig()).collect(
        untrained_policy("FetchReach-v4"), 10, 100
    )
    obs = np.concatenate([e.obs[:-1] for e in probe])
    goal = np.concatenate([e.desired_goal for e in probe])
    qg.obs_norm.update(obs)
    qg.goal_norm.update(goal)
    values = ValueEstimate(qg, guide, threshold=-1e9, top=1e9).values(obs, goal)
    low, high = np.quantile(values, [0.2, 0.8])
    estimate = ValueEstimate(qg, guide, float(low), float(high))
    return GuideSupervisor(estimate, guide, TakeoverRule(0.2, 0.5))


def classifier_supervisor() -> GuideSupervisor:
    """A classifier estimate on FetchReach, fitted in a second on made-up labels (the
    gripper's x beyond the median of the states a round visits): its margins mean nothing
    about the guide, but they are margins, on both sides of the takeover rule's two."""
    probe = LocalCollector(GymTask("FetchReach-v4"), 3, ExplorationConfig()).collect(
        untrained_policy("FetchReach-v4"), 10, 100
    )
    obs = np.concatenate([e.obs[:-1] for e in probe])
    goal = np.concatenate([e.desired_goal for e in probe])
    labels = obs[:, 0] > np.median(obs[:, 0])
    settings = ClassifierSettings(hidden=(16,), epochs=20)
    estimate, _ = fit_classifier(obs, goal, labels, precision=0.9, seed=0, settings=settings)
    return GuideSupervisor(estimate, resolve_guide("FetchReach-v4"), TakeoverRule(0.2, 0.5))


def assert_same_supervised(got, expected) -> None:
    assert [e.episode_id for e in got] == [e.episode_id for e in expected]
    for a, b in zip(got, expected, strict=True):
        assert_same_episode(a, b)  # every field, the supervisor's records included


def collect_both(task_id, supervisor, supervise_evaluation, tmp_path, min_steps, test_set_size):
    """The same round and evaluation, locally and on one worker over Zenoh."""
    task = GymTask(task_id)
    shape = task.info().shape
    snapshot = untrained_policy(task_id)
    local = LocalCollector(
        task, 3, ExplorationConfig(), test_set_size, supervisor, supervise_evaluation
    )
    expected = (local.collect(snapshot, 10, min_steps), local.evaluate(snapshot))
    z = ZenohCollector(
        task_id,
        3,
        ExplorationConfig(),
        EpisodeDims(shape.obs_dim, shape.goal_dim, shape.act_dim),
        WorkerOptions(local=1, timeout_s=60),
        test_set_size=test_set_size,
        work_dir=tmp_path,
        supervisor=spec_of(supervisor, task_id),
        supervise_evaluation=supervise_evaluation,
    )
    try:
        got = (z.collect(snapshot, 10, min_steps), z.evaluate(snapshot))
        report = z.report()
    finally:
        z.close()
    assert report.rejected == {} and report.lost_workers == {}
    return got, expected


@pytest.mark.parametrize("which", ["level_set_supervisor", "predicted_supervisor"])
def test_a_worker_supervises_exactly_as_local_collection_does(which, request, tmp_path):
    (train, evaluation), (local_train, local_eval) = collect_both(
        CARTPOLE, request.getfixturevalue(which), True, tmp_path, min_steps=300, test_set_size=3
    )
    assert_same_supervised(train, local_train)
    assert_same_supervised(evaluation, local_eval)
    # An untrained actor with noise needs the guide: the test compares takeovers, not
    # only their absence.
    for episodes in (train, evaluation):
        assert any(e.takeover.any() for e in episodes)
        assert all(np.isfinite(e.margin).all() for e in episodes)
        assert not any(e.violated for e in episodes)


def test_evaluation_on_workers_is_unsupervised_when_the_run_says_so(level_set_supervisor, tmp_path):
    (train, evaluation), (local_train, local_eval) = collect_both(
        CARTPOLE, level_set_supervisor, False, tmp_path, min_steps=100, test_set_size=2
    )
    assert_same_supervised(train, local_train)
    assert_same_supervised(evaluation, local_eval)
    assert any(e.guide_acted.any() for e in train)
    assert not any(e.guide_acted.any() for e in evaluation)
    assert all(np.isnan(e.margin).all() for e in evaluation)


@pytest.mark.parametrize(
    "make_supervisor", [value_supervisor, classifier_supervisor], ids=["value", "classifier"]
)
def test_a_worker_rebuilds_a_data_driven_estimate_from_its_arrays(tmp_path, make_supervisor):
    """The value estimate (Q^G's arrays) and the classifier (its network's arrays)."""
    (train, evaluation), (local_train, local_eval) = collect_both(
        "FetchReach-v4", make_supervisor(), True, tmp_path, min_steps=100, test_set_size=2
    )
    assert_same_supervised(train, local_train)
    assert_same_supervised(evaluation, local_eval)
    acted = np.concatenate([e.guide_acted for e in train + evaluation])
    assert acted.any() and not acted.all()


# -- the protocol, on hand-built frames --------------------------------------------------


def assign(spec: SupervisorSpec | None, digest: str | None = "d" * 32) -> Assign:
    p = policy()
    return Assign(
        "learner",
        2,
        "train",
        CARTPOLE,
        5,
        {},
        p.version,
        "p",
        [10],
        [],
        p,
        supervisor_digest=digest,
        supervisor=spec,
    )


def round_trip(message: Assign) -> Assign:
    got = decode(WORK_KEY, SECRET, JOB, encode(WORK_KEY, SECRET, JOB, message))
    assert isinstance(got, Assign)
    return got


def test_a_level_set_spec_round_trips_and_rebuilds_the_same_supervisor(level_set_supervisor):
    spec = spec_of(level_set_supervisor, CARTPOLE)
    got = round_trip(assign(spec, spec.digest()))
    assert got.supervisor == spec and got.supervisor_digest == spec.digest()
    rebuilt = build_supervisor(got.supervisor, CARTPOLE)
    assert rebuilt.rule == level_set_supervisor.rule
    np.testing.assert_array_equal(rebuilt.estimate.p, level_set_supervisor.estimate.p)  # type: ignore[attr-defined]
    # Later assignments name the digest only; unsupervised ones name none.
    bare = round_trip(assign(None, spec.digest()))
    assert bare.supervisor is None and bare.supervisor_digest == spec.digest()
    assert round_trip(assign(None, None)).supervisor_digest is None


def test_a_looked_ahead_spec_carries_its_lookahead_and_judges_actions(predicted_supervisor):
    spec = spec_of(predicted_supervisor, CARTPOLE)
    assert spec.fields["lookahead"] == 100
    got = round_trip(assign(spec, spec.digest()))
    assert got.supervisor == spec
    assert got.supervisor is not None
    rebuilt = build_supervisor(got.supervisor, CARTPOLE)
    assert rebuilt.rule == predicted_supervisor.rule and rebuilt.rule.judge_action
    assert isinstance(rebuilt.estimate, PredictedLevelSet) and rebuilt.estimate.horizon == 100
    rng = np.random.default_rng(2)
    obs = rng.uniform(-1, 1, (32, 4)) * [0.6, 0.4, 1.0, 2.0]
    goal, action = np.zeros((32, 2)), rng.uniform(-1, 1, (32, 1))
    ours, theirs = predicted_supervisor.estimate, rebuilt.estimate
    np.testing.assert_array_equal(theirs.margin(obs, goal), ours.margin(obs, goal))
    np.testing.assert_array_equal(
        theirs.margin_after(obs, goal, action),
        ours.margin_after(obs, goal, action),
    )
    # Another lookahead is another supervisor: workers cache by digest.
    assert (
        spec_of(
            build_supervisor(
                dataclasses.replace(spec, fields={**spec.fields, "lookahead": 50}), CARTPOLE
            ),
            CARTPOLE,
        ).digest()
        != spec.digest()
    )


def travelled(supervisor: GuideSupervisor, first_array: np.ndarray) -> GuideSupervisor:
    """The supervisor rebuilt from its spec after a frame's round trip, checked to carry
    ``first_array`` as raw bytes and to give the original's margins."""
    spec = spec_of(supervisor, "FetchReach-v4")
    frame = encode(WORK_KEY, SECRET, JOB, assign(spec, spec.digest()))
    assert first_array.tobytes() in frame
    got = decode(WORK_KEY, SECRET, JOB, frame)
    assert isinstance(got, Assign) and got.supervisor is not None
    assert got.supervisor.digest() == spec.digest()
    rebuilt = build_supervisor(got.supervisor, "FetchReach-v4")
    rng = np.random.default_rng(1)
    obs, goal = rng.standard_normal((64, 10)), rng.standard_normal((64, 3))
    np.testing.assert_array_equal(
        rebuilt.estimate.margin(obs, goal), supervisor.estimate.margin(obs, goal)
    )
    return rebuilt


def test_a_value_spec_travels_as_raw_arrays_and_rebuilds_the_same_margins():
    supervisor = value_supervisor()
    rebuilt = travelled(supervisor, spec_of(supervisor, "FetchReach-v4").arrays["w0"])
    assert not rebuilt.rule.judge_action
    # Judging actions by Q^G(s, a) travels too, and gives the same margins after actions.
    judging = GuideSupervisor(
        supervisor.estimate, supervisor.guide, TakeoverRule(0.2, 0.5, judge_action=True)
    )
    rebuilt = travelled(judging, spec_of(judging, "FetchReach-v4").arrays["w0"])
    assert rebuilt.rule.judge_action
    rng = np.random.default_rng(3)
    obs, goal = rng.standard_normal((16, 10)), rng.standard_normal((16, 3))
    action = rng.uniform(-1, 1, (16, 4))
    np.testing.assert_array_equal(
        rebuilt.estimate.margin_after(obs, goal, action),  # type: ignore[attr-defined]
        judging.estimate.margin_after(obs, goal, action),  # type: ignore[attr-defined]
    )


def test_a_classifier_spec_travels_as_raw_arrays_and_rebuilds_the_same_margins():
    supervisor = classifier_supervisor()
    spec = spec_of(supervisor, "FetchReach-v4")
    assert spec.estimator == "classifier" and spec.header()["threshold"] == spec.fields["threshold"]
    rebuilt = travelled(supervisor, spec.arrays["w0"])
    assert isinstance(rebuilt.estimate, ClassifierEstimate) and rebuilt.rule == supervisor.rule
    # Another threshold is another supervisor: workers must not reuse the one they built.
    other = dataclasses.replace(spec, fields={"threshold": spec.fields["threshold"] / 2})
    assert other.digest() != spec.digest()


def test_a_malformed_classifier_spec_is_refused_and_named():
    spec = spec_of(classifier_supervisor(), "FetchReach-v4")
    good = encode(WORK_KEY, SECRET, JOB, assign(spec, spec.digest()))
    header_cases = [
        (_edit("threshold", 1.0), "threshold 1.0 is not a probability in \\(0, 1\\)"),
        (_edit("threshold", "0.5"), "threshold is not a finite number"),
        (_edit("top", 0.0), "are not those of a 'classifier' spec"),
        (lambda h: h["supervisor"].pop("threshold"), "are not those of a 'classifier' spec"),
        (_edit("judge_action", True), "a 'classifier' spec cannot judge actions"),
    ]
    for edit, message in header_cases:
        with pytest.raises(ProtocolError, match=message) as info:
            decode(WORK_KEY, SECRET, JOB, resign(good, edit, key=WORK_KEY))
        assert info.value.reason == "invalid"
    arrays = spec.arrays
    missing = {k: v for k, v in arrays.items() if k != "std"}
    array_cases = [
        (missing, "missing \\['std'\\]"),
        ({**arrays, "w9": arrays["w0"]}, "extra \\['w9'\\]"),
        ({**arrays, "w1": arrays["w1"][:-1]}, "layer 1 has shapes"),
        ({**arrays, "mean": arrays["mean"][:-1]}, "mean and std are not two vectors"),
        ({**arrays, "w0": arrays["w0"].astype(np.int64)}, "'w0' is not finite floats"),
        ({**arrays, "b0": np.full_like(arrays["b0"], np.inf)}, "'b0' is not finite floats"),
        ({**arrays, "std": np.zeros_like(arrays["std"])}, "std is not positive"),
        ({**arrays, **spec_of(value_supervisor(), "FetchReach-v4").arrays}, "not an MLP"),
    ]
    for bad, message in array_cases:
        frame = encode(WORK_KEY, SECRET, JOB, assign(dataclasses.replace(spec, arrays=bad)))
        with pytest.raises(ProtocolError, match=message):
            decode(WORK_KEY, SECRET, JOB, frame)


def test_supervisor_records_of_an_episode_round_trip_bit_for_bit():
    ep = dataclasses.replace(
        episode(t=5),
        guide_acted=np.array([0, 1, 1, 0, 1], bool),
        takeover=np.array([0, 1, 0, 0, 1], bool),
        margin=np.array([0.9, 0.1, 0.3, 0.85, -0.2], np.float32),
        unsafe=np.array([0, 0, 0, 0, 1], bool),
    )
    key = JobKeys(JOB).from_worker("w0")
    got = decode(key, SECRET, JOB, encode(key, SECRET, JOB, EpisodeResult("w0", 0, ep)))
    assert isinstance(got, EpisodeResult)
    assert_same_episode(got.episode, ep)


def _edit(field: str, value):
    def edit(h):
        node = h["supervisor"]
        *parents, leaf = field.split(".")
        for part in parents:
            node = node[part]
        node[leaf] = value

    return edit


MALFORMED = [
    (_edit("estimator", "lyapunov"), "estimator 'lyapunov'"),
    (_edit("takeover_margin", 0.9), "supervisor margins must satisfy"),
    (_edit("release_margin", "0.8"), "release_margin is not a finite number"),
    (_edit("takeover_margin", 10**400), "takeover_margin is not a finite number"),
    (_edit("level_set.p", [[1.0, 0.0], [0.0]]), "level_set.p is not a rectangular"),
    (_edit("level_set.p", [["1", "0"], ["0", "1"]]), "level_set.p is not a rectangular"),
    (_edit("level_set.level", -1.0), "level_set.level -1.0 is not positive"),
    (_edit("level_set.goal_to_state", [[1.0, 0.0]]), "goal_to_state has 2 columns, not 4"),
    (_edit("level_set.wrap_dims", [7]), "wrap_dims \\[7\\] is not a list of state dimensions"),
    (_edit("pickle", "gASVAAAA"), "are not those of a 'model' spec"),
    (_edit("lookahead", -1), "lookahead -1 is not in 0..1000"),
    (_edit("lookahead", 5000), "lookahead 5000 is not in 0..1000"),
    (_edit("lookahead", 2.5), "lookahead 2.5 is not a whole number"),
    (_edit("lookahead", True), "lookahead True is not a whole number"),
    (_edit("judge_action", "yes"), "judge_action 'yes' is not true or false"),
    (_edit("judge_action", None), "judge_action None is not true or false"),
    (_edit("judge_action", True), "a 'model' spec with lookahead 0 cannot judge actions"),
    (lambda h: h.update(supervisor=[1, 2]), "the supervisor spec is not an object"),
    (lambda h: h.update(supervisor_digest=None), "a supervisor spec without its digest"),
]


@pytest.mark.parametrize(("edit", "message"), MALFORMED)
def test_a_malformed_level_set_spec_is_refused_and_named(level_set_supervisor, edit, message):
    spec = spec_of(level_set_supervisor, CARTPOLE)
    good = encode(WORK_KEY, SECRET, JOB, assign(spec, spec.digest()))
    with pytest.raises(ProtocolError, match=message) as info:
        decode(WORK_KEY, SECRET, JOB, resign(good, edit, key=WORK_KEY))
    assert info.value.reason == "invalid"


def test_malformed_q_g_arrays_are_refused_and_named():
    spec = spec_of(value_supervisor(), "FetchReach-v4")
    missing = dict(spec.arrays)
    del missing["obs_clip"]
    bad_chain = {**spec.arrays, "w1": spec.arrays["w1"][:, :-1]}
    as_ints = {**spec.arrays, "w0": spec.arrays["w0"].astype(np.int32)}
    not_finite = {**spec.arrays, "b0": np.full_like(spec.arrays["b0"], np.nan)}
    cases = [
        (missing, "missing \\['obs_clip'\\]"),
        (bad_chain, "layer 1 has shapes"),
        (as_ints, "'w0' is not finite floats"),
        (not_finite, "'b0' is not finite floats"),
    ]
    for arrays, message in cases:
        frame = encode(WORK_KEY, SECRET, JOB, assign(dataclasses.replace(spec, arrays=arrays)))
        with pytest.raises(ProtocolError, match=message):
            decode(WORK_KEY, SECRET, JOB, frame)
    # Q^G's arrays with no spec to belong to are refused too.
    frame = encode(WORK_KEY, SECRET, JOB, assign(spec))
    stripped = resign(frame, lambda h: h.pop("supervisor"), key=WORK_KEY)
    with pytest.raises(ProtocolError, match="supervisor arrays without a supervisor spec"):
        decode(WORK_KEY, SECRET, JOB, stripped)


def test_a_worker_counts_a_malformed_spec_and_keeps_serving(level_set_supervisor):
    import zenoh

    token = JobToken(JOB, SECRET)
    spec = spec_of(level_set_supervisor, CARTPOLE)
    good = encode(WORK_KEY, SECRET, JOB, assign(spec, spec.digest()))
    bad = resign(good, _edit("level_set.level", float("nan")), key=WORK_KEY)
    config = zenoh_config("peer", listen=[f"tcp/127.0.0.1:{free_port()}"])
    with zenoh.open(config) as session:
        worker = Worker(session, token, "w0")
        assert worker.receive(WORK_KEY, bad) is None
        assert worker.rejects.snapshot() == {"invalid": 1}
        received = worker.receive(WORK_KEY, good)
    assert isinstance(received, Assign) and received.supervisor == spec


# -- a whole run -------------------------------------------------------------------------

TIMING = {"wall_time", "steps_per_second", "train_seconds"}


def learning_rows(run: Path) -> list[dict]:
    rows = [json.loads(line) for line in (run / "metrics.jsonl").read_text().splitlines()]
    return [{k: v for k, v in r.items() if k not in TIMING} for r in rows]


def test_a_supervised_run_on_a_worker_equals_the_local_run(tmp_path, capsys):
    # Three rounds with gradient steps between them: later rounds run a trained actor.
    settings = {
        "schedule.test_set_size": 5,
        "schedule.train_every": 200,
        "schedule.learning_starts": 200,
        "schedule.gradient_steps": 20,
        "td3.hidden": "[16]",
        "td3.batch_size": 32,
        **FAST,
    }
    argv = [
        "train",
        "--task",
        CARTPOLE,
        "--supervisor",
        "on",
        "--steps",
        "600",
        "--eval-every",
        "300",
        "--no-progress",
    ]
    for key, value in settings.items():
        argv += ["--set", f"{key}={value}"]
    assert main([*argv, "--run-dir", str(tmp_path / "local")]) == 0
    assert main([*argv, "--workers", "1", "--run-dir", str(tmp_path / "remote")]) == 0
    assert "workers: episodes" in capsys.readouterr().out
    local, remote = learning_rows(tmp_path / "local"), learning_rows(tmp_path / "remote")
    assert remote == local  # takeover_fraction and safety_violations among every field
    assert [r["kind"] for r in local].count("train") == 3
    assert [r["kind"] for r in local].count("eval") >= 2
    assert all(r["takeover_fraction"] > 0 for r in local if r["kind"] == "train")
    assert sum(r["safety_violations"] for r in local) == 0
