"""The progress protocol: sinks get every phase start and end, and a few updates between."""

from __future__ import annotations

import numpy as np

from agent.config import TrainConfig
from agent.guide_q import fit_guide_q
from agent.progress import no_progress, tee, throttled
from agent.rollout import run_episode
from controllers.guides import resolve_guide
from controllers.tasks import GymTask


def test_throttled_passes_phase_starts_and_ends_and_drops_the_rest() -> None:
    now = [0.0]
    seen: list[tuple[str, int, int | None]] = []
    report = throttled(lambda *a: seen.append(a), interval_s=1.0, clock=lambda: now[0])
    for done in range(101):
        now[0] = done * 0.05  # 20 calls a second
        report("a", done, 100)
    report("b", 0, None)
    report("b", 1, None)
    # Starts and ends always, and one update a second between them (5 s of calls).
    assert seen[0] == ("a", 0, 100) and seen[-2] == ("a", 100, 100)
    assert [s[1] for s in seen[1:-2]] == [20, 40, 60, 80]
    # A new phase is reported at once; its next update waits for the interval.
    assert seen[-1] == ("b", 0, None)


def test_tee_reports_to_every_sink() -> None:
    first: list[tuple] = []
    second: list[tuple] = []
    tee(lambda *a: first.append(a), None, lambda *a: second.append(a))("p", 1, 2)
    assert first == second == [("p", 1, 2)]


def test_reporting_the_fit_of_q_g_changes_none_of_its_numbers() -> None:
    cfg = TrainConfig.build(
        {"task": "CartPoleGoal-v0", "method": "qfilter", "td3": {"hidden": [16], "batch_size": 16}}
    )
    task = GymTask(cfg.task)
    shape = task.info().shape
    guide = resolve_guide(cfg.task)
    episodes = [run_episode(task, guide, episode_id=i, reset_seed=i) for i in range(3)]
    calls: list[int] = []
    quiet, quiet_losses = fit_guide_q(cfg, shape, guide, episodes, 30, 0, no_progress)
    heard, heard_losses = fit_guide_q(
        cfg, shape, guide, episodes, 30, 0, lambda phase, done, total: calls.append(done)
    )
    assert calls == list(range(31))  # the start, then every gradient step
    assert quiet_losses == heard_losses
    for a, b in zip(quiet.critic.parameters(), heard.critic.parameters(), strict=True):
        assert np.array_equal(a.detach().numpy(), b.detach().numpy())
