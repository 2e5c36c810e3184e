"""The estimator 'simulator': the simulator itself as the model of the plant. Each proposed
action is tried in a copy of the episode's MuJoCo state, followed by the guide for
``simulator_horizon`` steps, and the guide takes over when one of the task's unsafe
predicates fires on the way (``supervisor.simulator_lookahead``); its settings,
``SimulatorSupervisorConfig``.

Nothing is fitted or cached: a reference for what a perfect model would give, for users
who train in simulation. Its description to a worker is its horizon alone; the worker's
episode loop hands it the worker's own environment."""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Any, Literal

import numpy as np
from pydantic import Field

from agent.supervisor_config import SupervisorConfig
from controllers.guides import Guide
from supervisor.estimate import RoAEstimate
from supervisor.estimators.registry import FitContext, Fitted
from supervisor.estimators.wire import integer
from supervisor.lyapunov import EstimateError
from supervisor.simulator_lookahead import SimulatorEstimate, not_mujoco

SIMULATOR_TAKEOVER_MARGIN = 0.0
"""The guide takes over when the lookahead goes unsafe (its margin is then below 0)."""
MAX_HORIZON = 1000
"""The longest ``supervisor.simulator_horizon``, and what a worker accepts."""


class SimulatorSupervisorConfig(SupervisorConfig):
    """'simulator': the simulator itself as the model. Each proposed action is tried in the
    episode's own environment (its MuJoCo state copied, the action applied, then the guide
    for simulator_horizon steps, the state restored exactly) and the guide takes over when
    one of the task's unsafe predicates fires on the way: what a perfect model of the
    plant would give, at the cost of those env steps. Nothing is fitted."""

    summary = (
        "each proposed action tried in a copy of the simulator's state, then the guide for "
        "simulator_horizon steps; the guide takes over when an unsafe predicate fires on the way."
    )

    estimator: Literal["simulator"] = "simulator"
    simulator_horizon: int = Field(
        10,
        ge=0,
        le=MAX_HORIZON,
        description="'simulator': guide steps looked ahead after the proposed action (the "
        "lookahead also stops where the episode ends). Every supervised step costs up to "
        "1 + simulator_horizon env steps of lookahead, twice on a step where the guide hands "
        "back (bench/supervisor_lookahead.py measures the rate).",
    )

    def judges_action_by_default(self) -> bool:
        return True


@dataclass(frozen=True)
class SimulatorReport:
    """What the lookahead is; nothing was fitted."""

    horizon: int

    def describe(self) -> str:
        h = self.horizon
        return (
            f"simulator lookahead: the guide takes over when the learner's action, then the "
            f"guide for {h} steps, tried in a copy of the simulator's state, reaches an unsafe "
            f"state; up to {h + 1} env steps of lookahead per supervised step"
        )

    def to_json(self) -> dict[str, Any]:
        return {"estimator": "simulator", "report": {"horizon": self.horizon}}


class SimulatorKind:
    name = "simulator"
    settings = SimulatorSupervisorConfig
    wire_fields = frozenset({"horizon"})

    def check_task(self, env_id: str) -> None:
        """A task whose environment is not MuJoCo: EstimateError, in one line."""
        import mujoco

        from controllers.tasks import make_env

        env = make_env(env_id)
        try:
            unwrapped = env.unwrapped
            model, data = getattr(unwrapped, "model", None), getattr(unwrapped, "data", None)
            if not isinstance(model, mujoco.MjModel) or not isinstance(data, mujoco.MjData):
                raise EstimateError(not_mujoco(env_id))
        finally:
            env.close()

    def load_or_fit(
        self, ctx: FitContext, settings: SimulatorSupervisorConfig, run_dir: Path | None
    ) -> Fitted:
        horizon = settings.simulator_horizon
        estimate = SimulatorEstimate(ctx.guide, horizon)
        return Fitted(estimate, SimulatorReport(horizon), SIMULATOR_TAKEOVER_MARGIN)

    def describe(
        self, estimate: RoAEstimate, env_id: str, guide: Guide
    ) -> tuple[dict[str, Any], dict[str, np.ndarray]] | None:
        if not isinstance(estimate, SimulatorEstimate):
            return None
        if estimate.guide != guide:
            raise ValueError(f"the estimate is of guide {estimate.guide}, not of {guide.name}")
        return {"horizon": estimate.horizon}, {}

    def check_wire(
        self, fields: dict[str, Any], arrays: dict[str, np.ndarray], judge_action: bool
    ) -> dict[str, Any]:
        horizon = integer(fields, "horizon", 0, MAX_HORIZON)
        if arrays:
            raise ValueError(f"a 'simulator' spec carries no arrays, not {sorted(arrays)}")
        return {"horizon": horizon}

    def rebuild(
        self, fields: dict[str, Any], arrays: dict[str, np.ndarray], env_id: str, guide: Guide
    ) -> RoAEstimate:
        return SimulatorEstimate(guide, fields["horizon"])

    def prepare_worker(self) -> None:
        pass

    def read_report(self, record: dict[str, Any]) -> SimulatorReport:
        return SimulatorReport(int(record["report"]["horizon"]))


SIMULATOR = SimulatorKind()
