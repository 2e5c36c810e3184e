"""The worker protocol on hand-built frames: round trips, and every way a frame is refused."""

import dataclasses
import json
import struct

import numpy as np
import pytest

from agent.episode import Episode
from agent.policy import PolicySnapshot
from service.transport.checks import EpisodeDims, check_episode
from service.transport.keys import JobKeys, JobToken
from service.transport.messages import Assign, EpisodeResult, Heartbeat, Stop, policy_digest
from service.transport.wire import ProtocolError, decode, encode

SECRET = b"s" * 32
JOB = "job1"
KEYS = JobKeys(JOB)
KEY = KEYS.from_worker("w0")


def episode(t=5, episode_id=7, success=1.0):
    rng = np.random.default_rng(0)
    return Episode(
        episode_id=episode_id,
        policy_version=3,
        obs=rng.standard_normal((t + 1, 10)).astype(np.float32),
        achieved_goal=rng.standard_normal((t + 1, 3)).astype(np.float32),
        desired_goal=rng.standard_normal((t, 3)).astype(np.float32),
        actions=rng.uniform(-1, 1, (t, 4)).astype(np.float32),
        rewards=-np.ones(t, np.float32),
        terminated=False,
        success=success,
    )


def policy(version=2):
    rng = np.random.default_rng(1)
    return PolicySnapshot(
        version=version,
        weights=(
            rng.standard_normal((13, 8)).astype(np.float32),
            np.zeros(8, np.float32),
            rng.standard_normal((8, 4)).astype(np.float32),
            np.zeros(4, np.float32),
        ),
        obs_mean=np.zeros(10, np.float32),
        obs_std=np.ones(10, np.float32),
        goal_mean=np.zeros(3, np.float32),
        goal_std=np.ones(3, np.float32),
        clip=5.0,
    )


def assert_same_episode(a, b):
    for f in dataclasses.fields(Episode):
        x, y = getattr(a, f.name), getattr(b, f.name)
        if isinstance(x, np.ndarray):
            assert x.dtype == y.dtype and x.shape == y.shape
            np.testing.assert_array_equal(x, y)
        else:
            assert x == y or (x != x and y != y), f.name  # NaN success equals NaN


@pytest.mark.parametrize("success", [1.0, 0.0, float("nan")])
def test_an_episode_round_trips_bit_for_bit(success):
    ep = episode(success=success)
    got = decode(KEY, SECRET, JOB, encode(KEY, SECRET, JOB, EpisodeResult("w0", 4, ep)))
    assert isinstance(got, EpisodeResult) and got.sender == "w0" and got.request_id == 4
    assert_same_episode(got.episode, ep)


def test_arrays_travel_as_raw_bytes_not_json_numbers():
    ep = episode(t=50)
    frame = encode(KEY, SECRET, JOB, EpisodeResult("w0", 0, ep))
    array_bytes = sum(
        a.nbytes for a in (ep.obs, ep.achieved_goal, ep.desired_goal, ep.actions, ep.rewards)
    )
    assert len(frame) < array_bytes + 1000
    assert ep.obs.tobytes() in frame


def test_an_assignment_carries_the_policy_and_its_digest():
    p = policy()
    msg = Assign(
        "learner",
        2,
        "train",
        "FetchReach-v4",
        5,
        {"noise_std": 0.2, "random_eps": 0.3},
        p.version,
        policy_digest(p),
        [10, 11],
        [],
        p,
    )
    key = KEYS.work("w0")
    got = decode(key, SECRET, JOB, encode(key, SECRET, JOB, msg))
    assert isinstance(got, Assign) and got.episode_ids == [10, 11] and got.policy is not None
    assert got.lease_s == msg.lease_s
    assert policy_digest(got.policy) == msg.policy_digest
    x = np.ones((2, 10), np.float32), np.ones((2, 3), np.float32)
    np.testing.assert_array_equal(got.policy.act(*x), p.act(*x))
    bare = dataclasses.replace(msg, policy=None)
    assert decode(key, SECRET, JOB, encode(key, SECRET, JOB, bare)).policy is None


def test_the_digest_changes_with_the_normaliser_even_when_the_version_does_not():
    p = policy(version=0)
    q = dataclasses.replace(p, obs_mean=p.obs_mean + 1)
    assert p.version == q.version and policy_digest(p) != policy_digest(q)


def test_heartbeat_and_stop_round_trip():
    assert decode(KEY, SECRET, JOB, encode(KEY, SECRET, JOB, Heartbeat("w0", 9))) == Heartbeat(
        "w0", 9
    )
    key = KEYS.control
    assert decode(key, SECRET, JOB, encode(key, SECRET, JOB, Stop("learner"))) == Stop("learner")


def reason(data, key=KEY, secret=SECRET, job=JOB):
    with pytest.raises(ProtocolError) as info:
        decode(key, secret, job, data)
    return info.value.reason


def resign(frame, header_edit=None, body=None, secret=SECRET, key=KEY):
    """Rebuild a frame with an edited header or body and a correct MAC: what a worker of
    another version, or a buggy one holding the secret, would send."""
    import hashlib
    import hmac

    (head_len,) = struct.unpack_from("<I", frame, 38)
    header = json.loads(frame[42 : 42 + head_len])
    rest_body = frame[42 + head_len :] if body is None else body
    if header_edit:
        header_edit(header)
    head = json.dumps(header).encode()
    rest = struct.pack("<I", len(head)) + head + rest_body
    mac = hmac.new(secret, key.encode() + b"\0" + frame[4:6] + rest, hashlib.sha256).digest()
    return frame[:6] + mac + rest


GOOD = encode(KEY, SECRET, JOB, EpisodeResult("w0", 0, episode()))


def test_garbage_short_and_foreign_magic_are_malformed():
    assert reason(b"") == "malformed"
    assert reason(b"\x00" * 100) == "malformed"
    assert reason(b"XXXX" + GOOD[4:]) == "malformed"


def test_a_frame_without_the_secret_or_moved_to_another_key_fails_authentication():
    assert reason(GOOD, secret=b"t" * 32) == "auth"
    assert reason(GOOD, key=KEYS.from_worker("w1")) == "auth"
    tampered = bytearray(GOOD)
    tampered[-1] ^= 1
    assert reason(bytes(tampered)) == "auth"


def test_another_protocol_version_is_refused_by_name():
    assert reason(GOOD[:4] + struct.pack("<H", 99) + GOOD[6:]) == "version"


def test_a_frame_of_another_job_is_foreign():
    other = encode(KEY, SECRET, "job2", EpisodeResult("w0", 0, episode()))
    assert reason(other) == "foreign"


def test_bad_array_specs_and_truncated_bodies_are_malformed():
    def object_dtype(h):
        h["arrays"][0][1] = "object"

    def negative(h):
        h["arrays"][0][2] = [-1, 10]

    def huge(h):
        h["arrays"][0][2] = [10**9, 10]

    for edit in (object_dtype, negative, huge):
        assert reason(resign(GOOD, edit)) == "malformed"
    (head_len,) = struct.unpack_from("<I", GOOD, 38)
    body = GOOD[42 + head_len :]
    assert reason(resign(GOOD, body=body[:-4])) == "malformed"
    assert reason(resign(GOOD, body=body + b"xx")) == "malformed"


def test_an_episode_whose_fields_differ_from_this_episode_is_invalid_and_named():
    def drop_success(h):
        del h["fields"]["success"]

    def add_field(h):
        h["fields"]["takeovers"] = 3

    def wrong_type(h):
        h["fields"]["episode_id"] = "seven"

    with pytest.raises(ProtocolError, match="missing \\['success'\\]"):
        decode(KEY, SECRET, JOB, resign(GOOD, drop_success))
    with pytest.raises(ProtocolError, match="extra \\['takeovers'\\]"):
        decode(KEY, SECRET, JOB, resign(GOOD, add_field))
    assert reason(resign(GOOD, wrong_type)) == "invalid"


def test_unknown_types_and_missing_fields_are_malformed():
    def unknown(h):
        h["type"] = "surprise"

    def no_request(h):
        del h["request_id"]

    assert reason(resign(GOOD, unknown)) == "malformed"
    assert reason(resign(GOOD, no_request)) == "malformed"


def test_check_episode_refuses_what_the_replay_buffer_could_not_take():
    dims = EpisodeDims(obs_dim=10, goal_dim=3, act_dim=4)
    check_episode(episode(), dims)
    with pytest.raises(ProtocolError, match="obs has shape"):
        check_episode(episode(), EpisodeDims(11, 3, 4))
    bad = episode()
    bad.obs[2, 0] = np.nan
    with pytest.raises(ProtocolError, match="not finite"):
        check_episode(bad, dims)
    short = dataclasses.replace(episode(), rewards=np.zeros(3, np.float32))
    with pytest.raises(ProtocolError, match="rewards"):
        check_episode(short, dims)


def test_job_tokens_round_trip_and_bad_files_name_the_problem(tmp_path):
    token = JobToken.new()
    path = token.write(tmp_path / "job.token")
    assert JobToken.read(path) == token
    assert path.stat().st_mode & 0o077 == 0
    (tmp_path / "bad").write_text("hello")
    with pytest.raises(ValueError, match="is not a Shepherd job token"):
        JobToken.read(tmp_path / "bad")
    with pytest.raises(ValueError, match="cannot read token file"):
        JobToken.read(tmp_path / "missing")
    with pytest.raises(ValueError, match="job id"):
        JobKeys("a/b")


def test_hostile_array_specs_are_malformed_not_a_crash():
    def unhashable_dtype(h):
        h["arrays"][0][1] = ["float32"]

    def overflowing(h):
        h["arrays"][0][2] = [2**40, 2**40, 2**40]

    def not_a_list(h):
        h["arrays"] = [5]

    for edit in (unhashable_dtype, overflowing, not_a_list):
        assert reason(resign(GOOD, edit)) == "malformed"


def test_a_failure_round_trips_and_an_eval_assignment_needs_a_seed_per_id():
    from service.transport.messages import Failure

    got = decode(KEY, SECRET, JOB, encode(KEY, SECRET, JOB, Failure("w0", 3, "no such task")))
    assert got == Failure("w0", 3, "no such task")
    key = KEYS.work("w0")
    bad = Assign("learner", 2, "eval", "FetchReach-v4", 5, {}, 0, "d", [-1, -2], [7], None)
    with pytest.raises(ProtocolError, match="'eval' assignment of 2 ids, 1 seeds"):
        decode(key, SECRET, JOB, encode(key, SECRET, JOB, bad))


def test_a_field_added_to_episode_passes_without_a_protocol_change(monkeypatch):
    """A per-step record added to Episode later travels as it is, with no protocol change."""
    import service.transport.wire

    @dataclasses.dataclass(frozen=True)
    class WithMore(Episode):
        operator_flag: np.ndarray = dataclasses.field(default_factory=lambda: np.zeros(0, bool))
        interventions: int = 0

    monkeypatch.setattr(service.transport.wire, "Episode", WithMore)
    base = episode()
    ep = WithMore(
        **{f.name: getattr(base, f.name) for f in dataclasses.fields(Episode)},
        operator_flag=np.array([0, 1, 1, 0, 0], bool),
        interventions=1,
    )
    got = decode(KEY, SECRET, JOB, encode(KEY, SECRET, JOB, EpisodeResult("w0", 0, ep))).episode
    assert isinstance(got, WithMore) and got.interventions == 1
    np.testing.assert_array_equal(got.operator_flag, ep.operator_flag)
    # A worker still on the old Episode is refused, with the missing fields named.
    monkeypatch.setattr(service.transport.wire, "Episode", Episode)
    old = encode(KEY, SECRET, JOB, EpisodeResult("w0", 0, base))
    monkeypatch.setattr(service.transport.wire, "Episode", WithMore)
    with pytest.raises(ProtocolError, match="missing \\['interventions', 'operator_flag'\\]"):
        decode(KEY, SECRET, JOB, old)


def test_the_predicates_of_an_episode_round_trip_by_name():
    ep = dataclasses.replace(
        episode(),
        unsafe=np.array([0, 0, 1, 1, 0], bool),
        unsafe_by=np.array([[0, 0], [0, 0], [1, 0], [1, 1], [0, 0]], bool),
        unsafe_names="object off the table;gripper into the table",
    )
    got = decode(KEY, SECRET, JOB, encode(KEY, SECRET, JOB, EpisodeResult("w0", 4, ep)))
    assert_same_episode(got.episode, ep)
    assert got.episode.violated_by() == {
        "object off the table": True,
        "gripper into the table": True,
    }


def test_check_episode_refuses_predicate_flags_that_do_not_match_their_names():
    dims = EpisodeDims(10, 3, 4)
    named = dataclasses.replace(
        episode(), unsafe_by=np.zeros((5, 1), bool), unsafe_names="object off the table"
    )
    check_episode(named, dims)
    for bad in (
        dataclasses.replace(named, unsafe_names="a;b"),  # two names, one column
        dataclasses.replace(named, unsafe_by=np.zeros((5, 1), np.float32)),
        dataclasses.replace(named, unsafe_by=np.zeros(5, bool)),
    ):
        with pytest.raises(ProtocolError, match="unsafe_by"):
            check_episode(bad, dims)
