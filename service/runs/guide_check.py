"""A guide judged on its own before a run trains with it or falls back to it.

Each guide a run uses (the one its method imitates, and the one its supervisor hands
control to) is measured once on the task's test set, alone: its success rate and its
unsafe episodes per predicate (``evaluate_guide``). The result is cached in
``$SHEPHERD_CACHE/guide_check`` (beside Q^G's) under a key of the task, the guide (its
name, its proficiency, and the source of the module that defines it, so that a user who
mends their guide gets it measured again) and the test set, so a later run costs nothing.

A guide that is unsafe on its own gets a warning; with ``--supervisor on`` the run is
refused, since falling back to such a guide, or imitating it under supervision, cannot
be safe, unless the run sets ``guidance.allow_unsafe_guide``.
"""

from __future__ import annotations

import hashlib
import json
from collections.abc import Callable
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Literal

from agent.config import TrainConfig
from agent.progress import JUDGING_GUIDE, ProgressFn, no_progress
from controllers.guides import Guide, GuideError, source_fingerprint
from controllers.registry import unsafe_predicates
from controllers.tasks import GymTask
from service.runs.cache import cache_root
from service.runs.guide_eval import GuideReport, evaluate_guide
from service.runs.run_guides import RunGuides
from supervisor.estimators.store import Folder

ALLOW_UNSAFE_SETTING = "guidance.allow_unsafe_guide"
"""The setting that lets a supervised run use a guide that is unsafe on its own."""
"""The progress phase of the measurement, counted in test episodes."""
CHECK_VERSION = 1
"""In every check's cache key: raised whenever what the check measures changes."""


Role = Literal["imitated", "fallback", "imitated and fallback"]
"""What a run uses a guide for: its method imitates it, its supervisor falls back to it."""


class UnsafeGuideError(GuideError):
    """A supervised run would use a guide that is unsafe on its own."""


@dataclass(frozen=True)
class GuideCheck:
    """A guide measured alone on the test set, and what the run uses it for."""

    role: Role
    report: GuideReport
    cache: Literal["hit", "miss"]

    @property
    def unsafe(self) -> bool:
        return self.report.unsafe_episodes > 0

    def describe(self) -> str:
        """The line a run prints for each guide it uses."""
        r = self.report
        return (
            f"guide {r.guide} ({self.role}; measured alone, cache {self.cache}): success rate "
            f"{r.success_rate:.2f} on {r.episodes} test pairs; {r.describe_safety()}"
        )

    def fired(self) -> str:
        """Which predicates fired, with their counts: ``object off the table in 33 of 100``."""
        r = self.report
        named = [f"{name} in {n}" for name, n in r.unsafe_by.items() if n > 0]
        what = ", ".join(named) if named else f"the task's own unsafe set in {r.unsafe_episodes}"
        return f"{what} of {r.episodes} test pairs"

    def warning(self) -> str:
        return (
            f"warning: guide {self.report.guide} is unsafe on its own ({self.fired()}); "
            "a run that imitates it or falls back to it learns or does what it does"
        )

    def refusal(self) -> str:
        return (
            f"guide {self.report.guide} is unsafe on its own ({self.fired()}), and "
            f"--supervisor on would {'fall back to' if 'fallback' in self.role else 'imitate'} "
            f"it; mend the guide, or set {ALLOW_UNSAFE_SETTING}=true to train anyway"
        )


def cache_dir() -> Path:
    return cache_root() / "guide_check"


def check_key(env_id: str, guide: Guide, episodes: int, gamma: float) -> str:
    depends_on = {
        "task": env_id,
        "guide": guide.name,
        "proficiency": asdict(guide.proficiency),
        "source": source_fingerprint(guide),
        "episodes": episodes,
        "gamma": gamma,
        "unsafe_predicates": sorted(unsafe_predicates(env_id)),
        "version": CHECK_VERSION,
    }
    return hashlib.sha256(json.dumps(depends_on, sort_keys=True).encode()).hexdigest()[:20]


def load_or_measure(
    task: GymTask,
    guide: Guide,
    episodes: int,
    gamma: float = 0.98,
    on_progress: ProgressFn = no_progress,
) -> tuple[GuideReport, Literal["hit", "miss"]]:
    """The guide's report on the first ``episodes`` test pairs, from the cache or measured
    (reported to ``on_progress`` episode by episode) and stored there."""
    folder = Folder(cache_dir())
    name = f"{check_key(task.env_id, guide, episodes, gamma)}.json"
    stored = folder.read_json(name)
    if stored is not None:
        return GuideReport.from_json(stored), "hit"
    done = [0]

    def one_more() -> None:
        done[0] += 1
        on_progress(JUDGING_GUIDE, done[0], episodes)

    on_progress(JUDGING_GUIDE, 0, episodes)
    report = evaluate_guide(task, guide, episodes, gamma, on_episode=one_more)
    folder.write_json(name, report.to_json())
    return report, "miss"


def guides_of(guides: RunGuides) -> list[tuple[Role, Guide]]:
    """The guides a run uses, by role: the one its method imitates, and the one its
    supervisor falls back to. One guide in both roles is measured once."""
    imitated, fallback = guides.imitated, guides.fallback
    if imitated is not None and fallback is not None and imitated == fallback:
        return [("imitated and fallback", imitated)]
    roles: list[tuple[Role, Guide | None]] = [("imitated", imitated), ("fallback", fallback)]
    return [(role, g) for role, g in roles if g is not None]


def check_guides(
    cfg: TrainConfig,
    task: GymTask,
    guides: RunGuides,
    *,
    allow_unsafe: bool | None = None,
    say: Callable[[str], None] = print,
    on_phase: ProgressFn = no_progress,
) -> list[GuideCheck]:
    """Measure (or recall) each guide the run uses, say what it does alone, warn where it
    is unsafe, and refuse a supervised run with an unsafe one unless ``allow_unsafe``
    (None: the run's ``guidance.allow_unsafe_guide``)."""
    if allow_unsafe is None:
        # Read by name: a config from before the setting existed has none (False).
        allow_unsafe = cfg.guidance.allow_unsafe_guide
    checks = []
    for role, guide in guides_of(guides):
        episodes, gamma = cfg.schedule.test_set_size, cfg.td3.gamma
        report, cache = load_or_measure(task, guide, episodes, gamma, on_phase)
        check = GuideCheck(role, report, cache)
        say(check.describe())
        if check.unsafe:
            if cfg.supervisor.enabled and not allow_unsafe:
                raise UnsafeGuideError(check.refusal())
            say(check.warning())
        checks.append(check)
    return checks
