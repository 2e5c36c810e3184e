"""The takeover rule: the learner acts until the state nears the edge of the guide's
estimated region of attraction; then the guide acts until the state is well inside again.

Two margins make the hysteresis: the guide takes over when the estimate's margin falls
below ``takeover_margin`` and hands back when it has risen to ``release_margin`` or
above. Without the gap, a state on the threshold would hand control back and forth
every step, and the learner would explore right along the edge.

The rule judges either the state (its margin now) or, with ``judge_action`` and an
estimate that can predict one step (``margin_after``), the learner's proposed action:
the margin of the state it would lead to. Judging the state must take over wherever
*some* action could leave the estimate; judging the action takes over only when *this*
one would.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Protocol, cast

import numpy as np

from controllers.protocols import Actor, Decision
from supervisor.estimate import RoAEstimate


@dataclass(frozen=True)
class TakeoverRule:
    takeover_margin: float = 0.2
    """The guide takes over when the margin falls below this."""
    release_margin: float = 0.5
    """The guide hands back once the margin is at least this."""
    judge_action: bool = False
    """Take over on the margin after the proposed action, not on the state's."""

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


class PredictsAction(Protocol):
    def margin_after(self, obs: np.ndarray, goal: np.ndarray, action: np.ndarray) -> np.ndarray:
        """Batched: the margin of the state that ``action`` leads to."""
        ...


class JudgesGuideAction(Protocol):
    guide: Actor

    def margin_and_guide_action(
        self, obs: np.ndarray, goal: np.ndarray
    ) -> tuple[np.ndarray, np.ndarray]:
        """Batched: the state's margin under the guide's action, and that action."""
        ...


class GuideSupervisor:
    """The ``Supervisor`` of the episode loop: an estimate, a guide and the takeover rule."""

    def __init__(self, estimate: RoAEstimate, guide: Actor, rule: TakeoverRule) -> None:
        if rule.judge_action and not hasattr(estimate, "margin_after"):
            raise ValueError(
                f"a {type(estimate).__name__} cannot judge actions (it predicts no step); "
                "judge the state instead"
            )
        self.estimate = estimate
        self.guide = guide
        self.rule = rule
        self.guide_in_control = False
        self._estimate_asks_our_guide = hasattr(estimate, "margin_and_guide_action") and (
            getattr(estimate, "guide", None) is guide
        )

    def reset(self) -> None:
        self.guide_in_control = False

    def decide(self, obs: np.ndarray, goal: np.ndarray, proposed: np.ndarray) -> Decision:
        was = self.guide_in_control
        guide_action: np.ndarray | None = None
        if not self.rule.judge_action:
            margin, guide_action = self._state_margin(obs, goal)
            self.guide_in_control = self.rule.guide_in_control(was, margin)
        else:
            # The guide hands back on the state's margin; the learner's action, on the step
            # it holds control or gets it back, is judged by the margin of where it leads.
            if was:
                margin, guide_action = self._state_margin(obs, goal)
                self.guide_in_control = margin < self.rule.release_margin
            if not self.guide_in_control:
                predictor = cast(PredictsAction, self.estimate)
                margin = float(predictor.margin_after(obs[None], goal[None], proposed[None])[0])
                self.guide_in_control = margin < self.rule.takeover_margin
        if not self.guide_in_control:
            return Decision(proposed, False, False, margin)
        if guide_action is None:
            guide_action = self.guide.act(obs[None], goal[None])[0]
        return Decision(np.asarray(guide_action, np.float32), True, not was, margin)

    def _state_margin(self, obs: np.ndarray, goal: np.ndarray) -> tuple[float, np.ndarray | None]:
        """The state's margin, and the guide's action where the estimate judged it by this
        supervisor's guide (acted on if the guide keeps control; None otherwise)."""
        if self._estimate_asks_our_guide:
            judged = cast(JudgesGuideAction, self.estimate)
            margins, actions = judged.margin_and_guide_action(obs[None], goal[None])
            return float(margins[0]), actions[0]
        return float(self.estimate.margin(obs[None], goal[None])[0]), None
