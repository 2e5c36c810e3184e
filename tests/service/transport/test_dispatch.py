"""The dispatcher's rules, on hand-built events and times: windows, leases, stalls, bans,
the reassignment of a lost worker's share, and the rounds' results. No process, socket
or sleep: the clock is the ``now`` each event carries."""

import numpy as np
import pytest

from agent.episode import Episode
from agent.policy import PolicySnapshot
from service.transport.checks import EpisodeDims
from service.transport.decisions import (
    Assignment,
    Rejected,
    RoundFinished,
    WorkerLost,
    WorkerReturned,
)
from service.transport.dispatch import Dispatcher, DispatchRules
from service.transport.messages import EpisodeResult, Failure, Heartbeat, Stop
from service.transport.rounds import evaluation_round, training_round

DIMS = EpisodeDims(obs_dim=2, goal_dim=1, act_dim=1)
RULES = DispatchRules(lease_s=5.0, stall_s=20.0, window=2)


def policy(version=0):
    return PolicySnapshot(
        version,
        (np.zeros((3, 1), np.float32), np.zeros(1, np.float32)),
        np.zeros(3),
        np.ones(3),
        np.zeros(1),
        np.ones(1),
        5.0,
    )


def episode(eid, steps=10, version=0):
    return Episode(
        eid,
        version,
        obs=np.zeros((steps + 1, 2)),
        achieved_goal=np.zeros((steps + 1, 1)),
        desired_goal=np.zeros((steps, 1)),
        actions=np.zeros((steps, 1)),
        rewards=np.zeros(steps),
        terminated=False,
        success=0.0,
    )


def key(worker):
    return f"shepherd/job/from/{worker}"


def beat(d, worker, now):
    return d.frame(key(worker), worker, Heartbeat(worker, 0), now)


def deliver(d, worker, request_id, eid, now, **kw):
    return d.frame(key(worker), worker, EpisodeResult(worker, request_id, episode(eid, **kw)), now)


def assigned(decisions):
    return {a.worker_id: a.episode_ids for a in decisions if isinstance(a, Assignment)}


def dispatcher(*workers, now=0.0, **kw):
    d = Dispatcher(RULES, DIMS, episode_steps_hint=10, **kw)
    for w in workers:
        d.token(w, True)
        beat(d, w, now)
    return d


def test_ids_go_one_at_a_time_to_the_least_loaded_worker_up_to_its_window():
    d = dispatcher("a", "b")
    d.add_round(training_round(1, policy(), first_id=0, min_steps=100))
    out = d.tick(0.0)
    assert assigned(out) == {"a": (0, 2), "b": (1, 3)}
    assert all(a.with_policy and a.request_id == 1 for a in out)
    assert d.tick(0.1) == []  # both windows are full


def test_a_fast_worker_takes_more():
    d = dispatcher("a", "b")
    d.add_round(training_round(1, policy(), first_id=0, min_steps=100))
    d.tick(0.0)
    assert deliver(d, "a", 1, 0, 1.0) == []
    assert assigned(d.tick(1.0)) == {"a": (4,)}
    deliver(d, "a", 1, 2, 2.0)
    deliver(d, "a", 1, 4, 2.0)
    assert assigned(d.tick(2.0)) == {"a": (5, 6)}
    assert d.summary({}).episodes_by_worker == {"a": 3}


def test_the_weights_travel_once_per_worker():
    d = dispatcher("a")
    snapshot = policy()
    d.add_round(training_round(1, snapshot, first_id=0, min_steps=10))
    [first] = d.tick(0.0)
    deliver(d, "a", 1, 0, 1.0)
    d.add_round(training_round(2, snapshot, first_id=1, min_steps=10))
    [second] = d.tick(1.0)
    assert (first.with_policy, second.with_policy) == (True, False)


def test_a_silent_worker_is_lost_banned_and_its_share_goes_to_the_others_in_order():
    d = dispatcher("a", "b")
    d.add_round(training_round(1, policy(), first_id=0, min_steps=100))
    d.tick(0.0)  # a: 0, 2; b: 1, 3
    beat(d, "b", 4.0)
    assert d.tick(5.0) == []  # a lease of 5 s is not yet over
    assert d.tick(5.5) == [WorkerLost("a", "silent for 5.5 s", banned=True, unfinished=2)]
    deliver(d, "b", 1, 1, 5.6)
    assert assigned(d.tick(5.6)) == {"b": (0,)}  # the lowest id first: a's
    assert d.summary({}).untrusted_workers == ["a"]
    assert d.summary({}).lost_workers == {"a": "silent for 5.5 s"}


def test_a_worker_without_work_has_no_lease():
    d = dispatcher("a")
    assert d.tick(100.0) == []
    assert d.summary({}).live_workers == ["a"]


def test_a_worker_that_heartbeats_but_delivers_nothing_is_lost_after_the_stall_time():
    d = dispatcher("a")
    d.add_round(training_round(1, policy(), first_id=0, min_steps=100))
    d.tick(0.0)  # its stall clock starts with its work
    for t in range(1, 21):
        beat(d, "a", float(t))
        assert d.tick(float(t)) == []
    assert d.tick(20.5) == [
        WorkerLost("a", "no episode for 20.5 s while holding work", banned=True, unfinished=2)
    ]


def test_a_banned_worker_is_refused_and_gets_no_work_when_it_comes_back():
    d = dispatcher("a", "b")
    d.add_round(training_round(1, policy(), first_id=0, min_steps=100))
    d.tick(0.0)
    beat(d, "b", 5.0)
    d.tick(5.5)  # a lost: silent
    assert d.token("a", True) == [WorkerReturned("a", trusted=False)]
    assert beat(d, "a", 6.0) == [
        Rejected("lost", key("a"), "worker a went silent; it is not trusted")
    ]
    assert deliver(d, "a", 1, 0, 6.0)[0].reason == "lost"
    assert "a" not in assigned(d.tick(6.0))


def test_a_worker_whose_token_goes_is_lost_not_banned_and_its_old_work_is_stale():
    d = dispatcher("a", "b")
    d.add_round(training_round(1, policy(), first_id=0, min_steps=100))
    d.tick(0.0)  # a: 0, 2; b: 1, 3
    lost = WorkerLost("a", "its liveliness token went away", banned=False, unfinished=2)
    assert d.token("a", False) == [lost]
    assert d.token("a", True) == [WorkerReturned("a", trusted=True)]
    beat(d, "a", 1.0)
    assert assigned(d.tick(1.0)) == {"a": (0, 2)}  # its ids, given back to it: not stale
    deliver(d, "b", 1, 1, 2.0)
    d.token("a", False)  # gone again, holding 0 and 2; b takes 0 next
    assert assigned(d.tick(2.0)) == {"b": (0,)}
    d.token("a", True)
    beat(d, "a", 2.5)
    assert deliver(d, "a", 1, 2, 3.0) == [
        Rejected("stale", key("a"), "work given to others when this worker left")
    ]


def test_an_exited_process_is_lost_and_banned_at_once():
    d = dispatcher("a")
    assert d.process_exited("a", -9) == [
        WorkerLost("a", "process exited with code -9", banned=True, unfinished=0)
    ]
    assert d.process_exited("a", -9) == []  # told once


def test_a_round_returns_the_shortest_run_of_ids_that_reaches_its_steps():
    d = dispatcher("a", "b")
    d.add_round(training_round(1, policy(), first_id=7, min_steps=25))
    assert assigned(d.tick(0.0)) == {"a": (7, 9), "b": (8,)}
    assert deliver(d, "b", 1, 8, 1.0) == []
    assert deliver(d, "a", 1, 9, 1.0) == []
    [done] = deliver(d, "a", 1, 7, 1.0)
    assert isinstance(done, RoundFinished) and done.error is None
    assert [e.episode_id for e in done.episodes] == [7, 8, 9]
    # What comes after its round ended is not needed, and frees the worker's window.
    assert deliver(d, "b", 1, 10, 2.0) == []
    assert d.summary({}).discarded == {"after its request ended": 1}


def test_short_episodes_make_the_round_ask_for_more():
    d = dispatcher("a")
    d.add_round(training_round(1, policy(), first_id=0, min_steps=20))
    assert assigned(d.tick(0.0)) == {"a": (0, 1)}
    deliver(d, "a", 1, 0, 1.0, steps=2)
    deliver(d, "a", 1, 1, 1.0, steps=2)
    # The first episode replaces the hint of 10: the mean is 2, so 16 steps to go ask
    # for eight more ids.
    assert assigned(d.tick(1.0)) == {"a": (2, 3)}
    assert d.rounds[1].todo == [4, 5, 6, 7, 8, 9]


def test_duplicates_unasked_ids_and_bad_episodes_are_not_stored():
    d = dispatcher("a", "b")
    d.add_round(training_round(1, policy(), first_id=0, min_steps=100))
    d.tick(0.0)
    deliver(d, "a", 1, 0, 1.0)
    assert deliver(d, "b", 1, 0, 1.0) == []
    assert d.summary({}).discarded == {"duplicate": 1}
    assert deliver(d, "a", 1, 50, 1.0) == [
        Rejected("unassigned", key("a"), "episode 50 was not asked of anyone")
    ]
    assert deliver(d, "a", 1, 2, 1.0, version=3) == [
        Rejected("invalid", key("a"), "policy version 3")
    ]
    assert d.rounds[1].received.keys() == {0}


def test_frames_from_an_unknown_worker_or_of_the_wrong_kind_are_refused():
    d = dispatcher("a")
    d.add_round(training_round(1, policy(), first_id=0, min_steps=100))
    d.tick(0.0)
    d.token("c", True)  # a token, but no authenticated heartbeat yet: not live
    assert deliver(d, "c", 1, 0, 1.0) == [
        Rejected("unassigned", key("c"), "an episode from unknown c")
    ]
    assert d.frame(key("a"), "a", Stop("a"), 1.0) == [
        Rejected("invalid", key("a"), "a Stop from a worker")
    ]
    assert d.frame(key("z"), "z", Failure("z", 1, "no"), 1.0)[0].reason == "invalid"


def test_a_failure_ends_its_round_with_the_workers_reason():
    d = dispatcher("a")
    d.add_round(training_round(1, policy(), first_id=0, min_steps=100))
    d.tick(0.0)
    assert d.frame(key("a"), "a", Failure("a", 1, "no such task"), 1.0) == [
        RoundFinished(1, error="worker a could not run its episodes: no such task")
    ]
    assert d.rounds == {} and d.workers["a"].outstanding == set()


def test_a_round_of_no_steps_ends_at_once():
    d = dispatcher()
    assert d.add_round(training_round(1, policy(), first_id=0, min_steps=0)) == [
        RoundFinished(1, episodes=[])
    ]


@pytest.mark.parametrize("supervise_evaluation", [True, False])
def test_an_evaluation_runs_each_test_seed_under_its_own_negative_id(supervise_evaluation):
    d = dispatcher("a", supervisor_digest="sup", supervise_evaluation=supervise_evaluation)
    d.add_round(evaluation_round(1, policy(), [11, 22, 33]))
    [a] = d.tick(0.0)
    assert a.episode_ids == (-3, -2)
    assert a.supervisor_digest == ("sup" if supervise_evaluation else None)
    assert a.round.reset_seeds == {-1: 11, -2: 22, -3: 33}
    for eid in (-3, -2):
        deliver(d, "a", 1, eid, 1.0)
    assert assigned(d.tick(1.0)) == {"a": (-1,)}
    [done] = deliver(d, "a", 1, -1, 2.0)
    assert [e.episode_id for e in done.episodes] == [-1, -2, -3]


def test_the_same_events_give_the_same_assignments():
    def run():
        d = dispatcher("a", "b", "c")
        d.add_round(training_round(1, policy(), first_id=0, min_steps=200))
        log = [assigned(d.tick(0.0))]
        for t, (w, eid) in enumerate([("b", 1), ("a", 0), ("b", 4), ("c", 2)], start=1):
            deliver(d, w, 1, eid, float(t))
            log.append(assigned(d.tick(float(t))))
        return log

    assert run() == run()
    assert run()[0] == {"a": (0, 3), "b": (1, 4), "c": (2, 5)}
