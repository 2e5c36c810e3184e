"""What the link makes of the dispatcher's assignments: the ``Assign`` message a worker
gets, with the weights and the supervisor only where the assignment says so."""

from service.transport.decisions import Assignment
from service.transport.link import LEARNER, JobTerms
from service.transport.messages import policy_digest
from service.transport.rounds import evaluation_round, training_round
from tests.service.transport.test_dispatch import policy

TERMS = JobTerms("FetchReach-v4", 3, {"noise_std": 0.2}, lease_s=2.0)


def test_a_training_assignment_carries_the_job_and_the_ids():
    snapshot = policy(version=4)
    round_ = training_round(7, snapshot, first_id=10, min_steps=100)
    message = TERMS.assign(Assignment("a", 7, (10, 12), True, None, False, round_))
    assert (message.sender, message.request_id, message.kind) == (LEARNER, 7, "train")
    assert (message.task, message.run_seed, message.lease_s) == ("FetchReach-v4", 3, 2.0)
    assert message.exploration == {"noise_std": 0.2}
    assert message.episode_ids == [10, 12] and message.reset_seeds == []
    assert message.policy is snapshot and message.policy_version == 4
    assert message.policy_digest == policy_digest(snapshot)
    assert message.supervisor is None and message.supervisor_digest is None


def test_an_evaluation_assignment_carries_the_test_seeds_of_its_ids():
    round_ = evaluation_round(2, policy(), [11, 22, 33])
    message = TERMS.assign(Assignment("a", 2, (-3, -1), False, "sup", False, round_))
    assert message.kind == "eval" and message.episode_ids == [-3, -1]
    assert message.reset_seeds == [33, 11]
    assert message.policy is None  # the worker holds these weights already
    assert message.supervisor_digest == "sup" and message.supervisor is None
