"""The guides of a run, resolved once: the one its method imitates and the one its
supervisor hands control to.

Both come from the run's config (``guidance.guide`` and its proficiency;
``TrainConfig.fallback_guide``), so a resumed run, and a simulator worker given the
fallback's import path, rebuild the same ones. Everything downstream (the guide check,
Q^G, every RoA estimate's fit, the supervisor, the learner) is handed these objects and
never resolves a guide from the task id again.
"""

from __future__ import annotations

from dataclasses import dataclass

from agent.config import TrainConfig
from agent.guidance import method_of
from controllers.guides import Guide, Proficiency, resolve_guide


@dataclass(frozen=True)
class RunGuides:
    """A run's guides by role."""

    imitated: Guide | None
    """What the BC term imitates, with the run's proficiency; None where the method
    imitates nothing."""
    fallback: Guide | None
    """What takes over under the supervisor, undegraded: the controller as its author
    wrote it, which every estimate is of; None where the supervisor is off."""


def fallback_guide(cfg: TrainConfig) -> Guide:
    """The guide that takes over under the supervisor, undegraded, as the config names it."""
    return resolve_guide(cfg.task, cfg.fallback_guide)


def run_guides(cfg: TrainConfig) -> RunGuides:
    """The run's guides, as its config names them (GuideError where one cannot be had)."""
    g = cfg.guidance
    imitated = None
    if method_of(cfg.method).needs_guide:
        proficiency = Proficiency(g.gain_scale, g.noise_std, g.random_prob)
        imitated = resolve_guide(cfg.task, g.guide, proficiency)
    fallback = None
    if cfg.supervisor.enabled:
        if (
            imitated is not None
            and imitated.path == cfg.fallback_guide
            and imitated.proficiency.is_perfect
        ):
            fallback = imitated  # one guide in both roles: loaded once
        else:
            fallback = fallback_guide(cfg)
    return RunGuides(imitated, fallback)
