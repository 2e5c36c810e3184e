"""The learning check's verdict on hand-built evaluations: the band is the baseline's own
seed-to-seed gap, and a final evaluation may fall at most 0.05 below the other side's worst."""

from __future__ import annotations

import sys
from pathlib import Path

import pytest

sys.path.insert(0, str(Path(__file__).resolve().parents[2] / "bench"))
from learning_check import Side, judge

# Seeds 0-2 average 0.5 (0.4, 0.5, 0.6 over two evaluations each); seeds 3-5 average 0.6.
BASELINE = Side(
    {0: [0.3, 0.5], 1: [0.4, 0.6], 2: [0.5, 0.7], 3: [0.4, 0.6], 4: [0.5, 0.7], 5: [0.6, 0.8]}
)


def candidate(shift: float, final_of_seed_0: float | None = None) -> Side:
    success = {s: [v + shift for v in BASELINE.success[s]] for s in (0, 1, 2)}
    if final_of_seed_0 is not None:
        success[0][-1] = final_of_seed_0
    return Side(success)


def test_a_candidate_inside_the_band_passes():
    v = judge("T", BASELINE, candidate(0.04))
    assert v.band == pytest.approx(0.1)
    assert (v.baseline, v.band_side, v.candidate) == pytest.approx((0.5, 0.6, 0.54))
    assert v.passed, v.failures


def test_a_mean_outside_the_band_fails_and_says_by_how_much():
    v = judge("T", BASELINE, candidate(-0.12))
    assert not v.passed
    assert any("outside the band 0.100" in why for why in v.failures)


def test_a_final_evaluation_below_the_other_sides_worst_by_more_than_the_slack_fails():
    # The baseline's worst final is 0.5; 0.46 is within 0.05 of it, 0.44 is not.
    assert judge("T", BASELINE, candidate(0.0, final_of_seed_0=0.46)).passed
    v = judge("T", BASELINE, candidate(0.0, final_of_seed_0=0.44))
    assert [why for why in v.failures if "final" in why] == [
        "candidate seed 0's final 0.44 is below the other side's worst seed (0.50) by more "
        "than 0.05"
    ]


def test_the_rule_on_finals_holds_both_ways():
    # A candidate far better at the end fails too: the baseline's seeds are then the ones
    # below, and an arithmetic change is to learn the same, not better.
    v = judge("T", BASELINE, Side({0: [0.5, 0.9], 1: [0.4, 0.95], 2: [0.6, 0.9]}))
    assert any(why.startswith("baseline seed 0's final") for why in v.failures)
