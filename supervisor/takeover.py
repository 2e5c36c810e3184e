"""The takeover rule: the learner acts until the state nears the edge of the guide's
estimated region of attraction; then the guide acts until the state is well inside again.

Two margins make the hysteresis: the guide takes over when the estimate's margin falls
below ``takeover_margin`` and hands back when it has risen to ``release_margin`` or
above. Without the gap, a state on the threshold would hand control back and forth
every step, and the learner would explore right along the edge.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from controllers.protocols import Actor, Decision
from supervisor.estimate import RoAEstimate


@dataclass(frozen=True)
class TakeoverRule:
    takeover_margin: float = 0.2
    """The guide takes over when the margin falls below this."""
    release_margin: float = 0.5
    """The guide hands back once the margin is at least this."""

    def __post_init__(self) -> None:
        if not self.takeover_margin < self.release_margin <= 1.0:
            raise ValueError(
                "supervisor margins must satisfy takeover_margin < release_margin <= 1, got "
                f"{self.takeover_margin} and {self.release_margin}"
            )

    def guide_in_control(self, was_in_control: bool, margin: float) -> bool:
        """Who controls this step, given who controlled the last one and the margin now."""
        if was_in_control:
            return margin < self.release_margin
        return margin < self.takeover_margin


class GuideSupervisor:
    """The ``Supervisor`` of the episode loop: an estimate, a guide and the takeover rule."""

    def __init__(self, estimate: RoAEstimate, guide: Actor, rule: TakeoverRule) -> None:
        self.estimate = estimate
        self.guide = guide
        self.rule = rule
        self.guide_in_control = False

    def reset(self) -> None:
        self.guide_in_control = False

    def decide(self, obs: np.ndarray, goal: np.ndarray, proposed: np.ndarray) -> Decision:
        margin = float(self.estimate.margin(obs[None], goal[None])[0])
        was = self.guide_in_control
        self.guide_in_control = self.rule.guide_in_control(was, margin)
        if not self.guide_in_control:
            return Decision(proposed, False, False, margin)
        action = np.asarray(self.guide.act(obs[None], goal[None])[0], np.float32)
        return Decision(action, True, not was, margin)
