"""Progress of the long steps of a job, reported as ``on_progress(phase, done, total)``.

A job spends minutes before its first training round: gathering the guide's rollouts for
Q^G, fitting Q^G, measuring it on the test pairs, calibrating or fitting the supervisor's
RoA estimate. Code that runs such a step (here, in ``supervisor`` and in the job's
stores) takes an optional ``ProgressFn`` and calls it as the step advances; it imports no
display. Whoever starts the job turns the calls into what its user sees: the CLI into
terminal bars, the service's job process into a record the REST API reads.

Reporting changes nothing computed: a ``ProgressFn`` gets counts, never a random draw or
a tensor. It may be called for every gradient step, so a sink that does real work (a
file write) wraps itself in ``throttled``.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from typing import Protocol

GUIDE_ROLLOUTS = "guide rollouts"
"""Q^G's data: noisy rollouts of the guide, counted in env steps."""
FITTING_QG = "fitting Q^G"
"""Policy evaluation of the guide, counted in gradient steps."""
MEASURING_QG = "measuring Q^G"
"""The guide on the test pairs, for V^G(s0) against its returns, counted in episodes."""
ROA_CALIBRATION = "RoA calibration"
"""The supervisor's estimate: perturbed guide rollouts labelled by whether the guide
recovers (counted in episodes), or the model's certified level set (one fit)."""
ROA_FIT = "RoA fit"
"""What an estimate fits after its calibration data: the classifier's network, the
model's lookahead check (one fit each)."""
RISK_ROLLOUTS = "risk rollouts"
"""The risk critic's data: perturbed guide rollouts, counted in env steps."""
RISK_HELD_OUT = "risk held-out rollouts"
"""Rollouts kept out of the risk critic's fit to choose its threshold, in episodes."""
FITTING_RISK = "fitting the risk critic"
"""The risk critic's policy evaluation, counted in gradient steps."""
JUDGING_GUIDE = "judging the guide"
"""A guide run alone on the test set before a run uses it, counted in episodes."""
TRAINING = "training"
"""The training rounds, counted in env steps."""

UNITS = {
    GUIDE_ROLLOUTS: "step",
    FITTING_QG: "grad step",
    MEASURING_QG: "episode",
    ROA_CALIBRATION: "episode",
    ROA_FIT: "fit",
    RISK_ROLLOUTS: "step",
    RISK_HELD_OUT: "episode",
    FITTING_RISK: "grad step",
    JUDGING_GUIDE: "episode",
    TRAINING: "step",
}
"""What each phase counts, for displays; a phase not listed counts items."""


class ProgressFn(Protocol):
    """Called as a long step advances: ``done`` of ``total`` (None: not known ahead)."""

    def __call__(self, phase: str, done: int, total: int | None) -> None: ...


def no_progress(phase: str, done: int, total: int | None) -> None:
    """The default: nobody is watching."""


def tee(*sinks: ProgressFn | None) -> ProgressFn:
    """One ``ProgressFn`` that reports to each of ``sinks`` (None entries left out)."""
    chosen = [s for s in sinks if s is not None]

    def report(phase: str, done: int, total: int | None) -> None:
        for sink in chosen:
            sink(phase, done, total)

    return report


def throttled(
    sink: ProgressFn, interval_s: float = 0.25, clock: Callable[[], float] = time.monotonic
) -> ProgressFn:
    """``sink`` called at most once per ``interval_s``, except for what a watcher must not
    miss: the first report of a phase and its last (``done == total``)."""
    last_phase: list[str | None] = [None]
    last_at = [float("-inf")]

    def report(phase: str, done: int, total: int | None) -> None:
        now = clock()
        new_phase = phase != last_phase[0]
        if new_phase or done == total or now - last_at[0] >= interval_s:
            last_phase[0], last_at[0] = phase, now
            sink(phase, done, total)

    return report
