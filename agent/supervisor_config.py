"""The ``supervisor`` section of a run's config: the settings every RoA estimator
shares, and each estimator's own in a subclass, registered by its name.

``TrainConfig.supervisor`` is the subclass its ``estimator`` names (``SupervisorSection``
in ``agent.supervisor_section``): validated as that class and dumped with its fields, for
the built-in estimators here and for any registered later
(``supervisor.kinds.register_estimator`` registers its settings).
"""

from __future__ import annotations

from typing import Any, Literal

from pydantic import BaseModel, ConfigDict, Field, model_validator


class SupervisorConfig(BaseModel):
    """The supervisor: the guide takes over near the edge of its estimated region of
    attraction (RoA) and keeps control until the state is well inside again (DESIGN.md).

    The settings every estimator shares. Each estimator adds its own in a subclass,
    registered by its ``estimator`` name (``register_supervisor_settings``); a run's
    ``supervisor`` section is the subclass its ``estimator`` names."""

    model_config = ConfigDict(frozen=True, extra="forbid", validate_default=True)

    enabled: bool = Field(
        False, description="Supervise every step (collection and, see below, evaluation)."
    )
    estimator: str = Field(
        "model",
        description="'model': a Lyapunov level set from the task's symbolic model, certified "
        "by IPOPT and checked in simulation (tasks with a model: CartPoleGoal-v0). 'value': "
        "for tasks without one, the guide's value V^G = Q^G(s, a_G) above a threshold "
        "calibrated on guide rollouts from perturbed states (Q^G fitted as for qfilter). "
        "'classifier': for tasks without one, P(guide recovers | s, g) from a small MLP "
        "fitted on such rollouts, above a threshold chosen the same way. 'risk': a learned "
        "critic Q_risk(s, a) of the chance that doing the learner's action and then "
        "following the guide ends unsafe; the guide takes over when it exceeds eps. "
        "'simulator': each proposed action tried in a copy of the simulator's state, then "
        "the guide for simulator_horizon steps; the guide takes over when an unsafe "
        "predicate fires on the way. A supervised run that names none uses its task's "
        "(the task registry's supervisor_estimator).",
    )
    takeover_margin: float | None = Field(
        None,
        lt=1.0,
        description="The guide takes over when the estimate's margin (1 inside, 0 on its "
        "boundary) falls below this. None: the estimate's certified one-step margin, above "
        "which no single action can leave the estimate.",
    )
    release_margin: float = Field(
        0.8, gt=0.0, le=1.0, description="The guide hands back once the margin is this or more."
    )
    judge: Literal["action", "state"] | None = Field(
        None,
        description="What the takeover rule judges. 'action': the learner's proposed action, "
        "by the margin of where it leads ('model' with a lookahead: the state the model "
        "predicts after it; 'value': Q^G(s, a), the value of doing it and then following "
        "the guide; 'risk' and 'simulator': the risk of doing it, or a lookahead in the "
        "simulator after it); 'state': the margin of the state alone. None: 'action' for "
        "'model' with a lookahead, 'risk' and 'simulator', 'state' otherwise. The "
        "classifier can only judge the state.",
    )
    in_evaluation: bool = Field(
        True, description="Supervise the evaluation episodes too (the deployed system)."
    )

    @classmethod
    def json_schema_rules(cls, schema: dict[str, Any]) -> None:
        """Write into this section's JSON schema (its variant in a ``supervisor`` section's)
        what its validators check beyond the fields' own constraints, where JSON Schema
        can say it: a section of an estimator other than the default one names it (without
        ``estimator`` a section is the default's, whose settings these are not)."""
        default = SupervisorConfig.model_fields["estimator"].default
        if cls.model_fields["estimator"].default != default:
            schema["required"] = sorted({*schema.get("required", ()), "estimator"})
        # supervisor_section drops another estimator's setting at its default (a section
        # stored when one class held them all): allowed, at that value only.
        for settings in SUPERVISOR_SETTINGS.values():
            owner = settings.model_fields["estimator"].default
            for key, field in settings.model_fields.items():
                if key in cls.model_fields or key in schema["properties"]:
                    continue
                value = field.default
                # A const of None would be dropped from the OpenAPI document (FastAPI
                # leaves out None values): null is a type.
                only = (
                    {"type": "null"}
                    if value is None
                    else {"const": list(value) if isinstance(value, tuple) else value}
                )
                schema["properties"][key] = {
                    **only,
                    "description": f"A setting of estimator '{owner}': accepted here at "
                    "its default only, and dropped.",
                }
        schema["description"] = (
            f"{schema.get('description', '')} Also checked: takeover_margin, when a number, "
            "below release_margin (a comparison JSON Schema cannot state)."
        ).strip()

    @model_validator(mode="after")
    def _margins_ordered(self) -> SupervisorConfig:
        if self.takeover_margin is not None and self.takeover_margin >= self.release_margin:
            raise ValueError("takeover_margin must be below release_margin")
        return self

    @model_validator(mode="after")
    def _judge_possible(self) -> SupervisorConfig:
        refusal = self.cannot_judge_action()
        if self.judge == "action" and refusal is not None:
            raise ValueError(f"judge: {refusal}")
        return self

    def cannot_judge_action(self) -> str | None:
        """Why this estimate cannot judge the learner's action; None: it can."""
        return None

    def judges_action_by_default(self) -> bool:
        """What ``judge`` None means: judge the action (True) or the state."""
        return False

    @property
    def judges_action(self) -> bool:
        """What the takeover rule judges, with ``judge`` None resolved."""
        if self.judge is None:
            return self.judges_action_by_default()
        return self.judge == "action"


SUPERVISOR_SETTINGS: dict[str, type[SupervisorConfig]] = {}
"""The settings class of each estimator, by its ``estimator`` name."""


def register_supervisor_settings(settings: type[SupervisorConfig]) -> type[SupervisorConfig]:
    """Make ``settings`` the section of the estimator its ``estimator`` default names."""
    name = settings.model_fields["estimator"].default
    if not isinstance(name, str) or not name:
        raise ValueError(f"{settings.__name__} names no estimator (its 'estimator' default)")
    known = SUPERVISOR_SETTINGS.get(name)
    if known is not None and known is not settings:
        raise ValueError(f"estimator '{name}' already has its settings: {known.__name__}")
    SUPERVISOR_SETTINGS[name] = settings
    return settings


@register_supervisor_settings
class ModelSupervisorConfig(SupervisorConfig):
    """'model': a Lyapunov level set of the task's symbolic model, looked ahead on it."""

    estimator: Literal["model"] = "model"
    lookahead: int = Field(
        100,
        ge=0,
        le=1000,
        description="'model' only: guide steps the estimate looks ahead on the task's model. "
        "A state is inside when the guide, from it, stays in the safe box and ends inside the "
        "certified level set; the learner's proposed action is judged by the margin of the "
        "state it leads to, and the guide takes over only when that one is below the takeover "
        "margin (default then 0.1, for the model's error). 0: the level set alone, and the "
        "state judged, with its certified one-step takeover margin.",
    )
    starts: int = Field(24, ge=1, description="IPOPT starts for the level set's certificate.")
    check_samples: int = Field(
        200, ge=1, description="States inside the level set simulated to check it."
    )
    conservatism_samples: int = Field(
        600, ge=1, description="States in a box around the estimate simulated for its report."
    )

    def cannot_judge_action(self) -> str | None:
        if self.lookahead == 0:
            return (
                "the level set alone (lookahead 0) cannot judge actions; give it a "
                "lookahead, or set judge=state"
            )
        return None

    def judges_action_by_default(self) -> bool:
        return self.lookahead > 0

    @classmethod
    def json_schema_rules(cls, schema: dict[str, Any]) -> None:
        super().json_schema_rules(schema)
        # cannot_judge_action: judge 'action' with lookahead 0 is refused.
        schema["not"] = {
            "required": ["lookahead", "judge"],
            "properties": {"lookahead": {"const": 0}, "judge": {"const": "action"}},
        }


class PerturbedRolloutsConfig(SupervisorConfig):
    """What the data-driven estimates share: states labelled by perturbed guide rollouts."""

    value_precision: float = Field(
        0.9,
        gt=0.0,
        le=1.0,
        description="'value' and 'classifier': the guide must recover at least this share of "
        "the calibration states inside the estimate (above its threshold).",
    )
    perturb_steps: int = Field(
        20,
        ge=0,
        description="'value' and 'classifier': each calibration episode starts with up to "
        "this many uniformly random actions before the guide takes over.",
    )


@register_supervisor_settings
class ValueSupervisorConfig(PerturbedRolloutsConfig):
    """'value': the guide's value V^G above a calibrated threshold."""

    estimator: Literal["value"] = "value"
    calibration_episodes: int = Field(
        200, ge=10, description="'value': guide rollouts from perturbed states to calibrate on."
    )


@register_supervisor_settings
class ClassifierSupervisorConfig(PerturbedRolloutsConfig):
    """'classifier': P(guide recovers | s, g) from a small MLP, above a chosen threshold."""

    estimator: Literal["classifier"] = "classifier"
    classifier_episodes: int = Field(
        2500,
        ge=20,
        description="'classifier': guide rollouts from perturbed states (one labelled state "
        "each): 60% to fit the network on, 20% to choose its threshold on, 20% held out for "
        "the report. More than 'value' needs: the network learns the boundary from them "
        "(bench/roa_estimators.py: its 1000-state fits fell short of 0.9 precision on "
        "FetchPickAndPlace held-out states, its 2000-state ones did not).",
    )
    classifier_hidden: tuple[int, ...] = Field(
        (64, 64),
        min_length=1,
        description="'classifier': hidden layer widths of its MLP.",
        # What _widths_positive checks, for the JSON schema (its message stays the same).
        json_schema_extra={"items": {"type": "integer", "minimum": 1}},
    )
    classifier_epochs: int = Field(
        100, ge=1, description="'classifier': passes over the fit states (Adam, batch 128)."
    )

    def cannot_judge_action(self) -> str | None:
        return (
            "the classifier estimate cannot judge actions (it predicts no step); "
            "set judge=state, or use estimator=value or model"
        )

    @classmethod
    def json_schema_rules(cls, schema: dict[str, Any]) -> None:
        super().json_schema_rules(schema)
        # cannot_judge_action: the state only.
        schema["properties"]["judge"]["anyOf"] = [{"const": "state"}, {"type": "null"}]

    @model_validator(mode="after")
    def _widths_positive(self) -> ClassifierSupervisorConfig:
        if any(w <= 0 for w in self.classifier_hidden):
            raise ValueError("classifier_hidden: every layer width must be positive")
        return self


@register_supervisor_settings
class RiskSupervisorConfig(SupervisorConfig):
    """'risk': Q_risk(s, a), the discounted probability that an unsafe predicate fires when
    doing a and then following the guide, fitted by policy evaluation of the guide on
    perturbed guide rollouts and updated online from every training transition (Recovery
    RL, Thananjeyan et al. 2021). The guide takes over when Q_risk(s, a) > eps."""

    estimator: Literal["risk"] = "risk"
    risk_collect_steps: int = Field(
        10_000,
        ge=100,
        description="'risk': env steps of perturbed guide rollouts to fit the critic on (one "
        "to three minutes on a Fetch task on this project's two busy cores). Each rollout is "
        "the guide, with random, noisy or held random actions for up to risk_perturb_steps "
        "steps from a random step up to risk_perturb_start, so that the violations bad "
        "actions cause are in the data.",
    )
    risk_gradient_steps: int = Field(
        3_000, ge=0, description="'risk': gradient steps of the critic's first fit."
    )
    risk_eval_episodes: int = Field(
        100,
        ge=10,
        description="'risk': held-out perturbed rollouts that eps is chosen on, by the "
        "precision and recall of Q_risk(s, a) > eps against the violations that followed.",
    )
    risk_perturb_steps: int = Field(
        20, ge=1, description="'risk': the longest perturbation of a rollout (steps)."
    )
    risk_perturb_start: int = Field(
        40, ge=0, description="'risk': the latest step a rollout's perturbation starts at."
    )
    risk_noise_std: float = Field(
        0.5,
        ge=0.0,
        description="'risk': the std of the Gaussian noise on the guide's action (a third of "
        "the perturbations) and on a held random action (another third); the last third act "
        "uniformly at random.",
    )
    risk_gamma: float = Field(
        0.9, gt=0.0, lt=1.0, description="'risk': the discount of the risk (gamma_risk)."
    )
    risk_hidden: tuple[int, ...] = Field(
        (128, 128),
        min_length=1,
        description="'risk': hidden widths of both heads' MLPs.",
        # What _risk_widths_positive checks, for the JSON schema (its message stays the same).
        json_schema_extra={"items": {"type": "integer", "minimum": 1}},
    )
    risk_batch_size: int = Field(256, ge=1, description="'risk': minibatch size.")
    risk_recall: float | None = Field(
        0.9,
        gt=0.0,
        le=1.0,
        description="'risk': the largest eps that flags at least this share of the held-out "
        "rollouts' violations; None: eps with the best F-score. On FetchPush (none, seed 0, "
        "10k, the safe guide) 0.9 left 17 unsafe training episodes of 200 and the F-score "
        "108, against 167 unsupervised: with a safe guide the rollouts' violations are few, "
        "and the F-score's eps lets most of the learner's through.",
    )
    risk_online_steps: int = Field(
        100,
        ge=0,
        description="'risk': gradient steps of the critic per training round, on its buffer "
        "of the fit rollouts and every training transition (0: no online updates). The new "
        "weights judge the next round, in this process or on simulator workers; an "
        "overlapped collector without workers (--overlap) keeps the first fit's.",
    )
    risk_buffer: int = Field(
        200_000, ge=1000, description="'risk': transitions the online buffer keeps."
    )

    def judges_action_by_default(self) -> bool:
        return True

    @model_validator(mode="after")
    def _risk_widths_positive(self) -> RiskSupervisorConfig:
        if any(w <= 0 for w in self.risk_hidden):
            raise ValueError("risk_hidden: every layer width must be positive")
        return self


@register_supervisor_settings
class SimulatorSupervisorConfig(SupervisorConfig):
    """'simulator': the simulator itself as the model. Each proposed action is tried in the
    episode's own environment (its MuJoCo state copied, the action applied, then the guide
    for simulator_horizon steps, the state restored exactly) and the guide takes over when
    one of the task's unsafe predicates fires on the way: what a perfect model of the
    plant would give, at the cost of those env steps. Nothing is fitted."""

    estimator: Literal["simulator"] = "simulator"
    simulator_horizon: int = Field(
        10,
        ge=0,
        le=1000,
        description="'simulator': guide steps looked ahead after the proposed action (the "
        "lookahead also stops where the episode ends). Every supervised step costs up to "
        "1 + simulator_horizon env steps of lookahead, twice on a step where the guide hands "
        "back (bench/supervisor_lookahead.py measures the rate).",
    )

    def judges_action_by_default(self) -> bool:
        return True
