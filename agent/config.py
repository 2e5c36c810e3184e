"""Typed, frozen configuration for the learner.

One schema serves the CLI (``--set section.field=value``), the run directory
(``config.json``) and, later, the REST API and the job store. Every field carries
its default and the reason for it; a bad value fails when the config is built,
with a message that names the field.
"""

from __future__ import annotations

import json
from typing import Annotated, Any, Literal

from pydantic import (
    BaseModel,
    BeforeValidator,
    ConfigDict,
    Field,
    GetJsonSchemaHandler,
    SerializeAsAny,
    ValidationError,
    ValidationInfo,
    model_validator,
)
from pydantic.json_schema import JsonSchemaValue
from pydantic_core import CoreSchema, PydanticCustomError


class ConfigError(ValueError):
    """A configuration value is invalid; the message names the field."""


class _Frozen(BaseModel):
    model_config = ConfigDict(frozen=True, extra="forbid", validate_default=True)


class TD3Config(_Frozen):
    """TD3 (Fujimoto et al. 2018) with the paper's settings (Bøhn et al., Sec. IV-A)."""

    gamma: float = Field(0.98, gt=0.0, lt=1.0, description="Discount factor (paper: 0.98).")
    tau: float = Field(
        0.005, gt=0.0, le=1.0, description="Polyak rate of the target networks (TD3: 0.005)."
    )
    policy_delay: int = Field(
        2, ge=1, description="Critic updates per actor and target update (TD3: 2)."
    )
    target_noise: float = Field(
        0.2, ge=0.0, description="Std of the target policy smoothing noise (TD3: 0.2)."
    )
    target_noise_clip: float = Field(
        0.5, ge=0.0, description="Clip of the target policy smoothing noise (TD3: 0.5)."
    )
    actor_lr: float = Field(1e-3, gt=0.0, description="Adam learning rate of the actor (paper).")
    critic_lr: float = Field(1e-3, gt=0.0, description="Adam learning rate of the critics (paper).")
    hidden: tuple[int, ...] = Field(
        (400, 300), min_length=1, description="Hidden layer widths of actor and critics (paper)."
    )
    action_l2: float = Field(
        0.01, ge=0.0, description="L2 penalty on the actor's output pre-activations (paper: 0.01)."
    )
    clip_target: bool = Field(
        True,
        description="Clip critic targets to the returns the task can produce, "
        "[r_min/(1-gamma), r_max/(1-gamma)]; for the Fetch tasks [-1/(1-gamma), 0] (paper).",
    )
    batch_size: int = Field(100, ge=1, description="Minibatch size (paper: 100).")

    @model_validator(mode="after")
    def _widths_positive(self) -> TD3Config:
        if any(w <= 0 for w in self.hidden):
            raise ValueError("hidden: every layer width must be positive")
        return self


class ReplayConfig(_Frozen):
    """Replay buffer with Hindsight Experience Replay (Andrychowicz et al. 2017)."""

    capacity: int = Field(1_000_000, ge=1000, description="Transitions kept (paper: 1e6).")
    her_k: int = Field(
        4,
        ge=0,
        description="HER 'future' relabelling ratio k: a sampled transition gets a future "
        "achieved goal with probability k/(k+1) (k=4 gives 0.8). 0 switches HER off.",
    )
    normalizer_clip: float = Field(
        5.0, gt=0.0, description="Clip of normalised observations and goals (HER baselines: 5)."
    )
    normalizer_eps: float = Field(
        0.01, gt=0.0, description="Floor of the normaliser's std (HER baselines: 0.01)."
    )


class ExplorationConfig(_Frozen):
    """Behaviour policy: pi(s) + N(0, sigma), and with some probability a uniform action.

    The paper's behaviour policy adds Gaussian noise only ('with parameters selected to
    suit the problem'); the std is that of the HER baselines for the Fetch tasks. Their
    uniform random actions (probability 0.3) are off by default: on PickAndPlace with
    its guide they open the gripper often enough that carried objects are rarely lifted,
    and qfilter learned several times slower with them (README, Results).
    """

    noise_std: float = Field(
        0.2, ge=0.0, description="Std of the Gaussian action noise, in units of the action range."
    )
    random_eps: float = Field(
        0.0,
        ge=0.0,
        le=1.0,
        description="Probability of a uniformly random action per step (HER baselines: 0.3).",
    )


class ScheduleConfig(_Frozen):
    """When to train, evaluate and checkpoint, counted in environment steps."""

    train_every: int = Field(
        1000, ge=1, description="Environment steps collected per training round (paper: 1000)."
    )
    gradient_steps: int = Field(
        1000, ge=0, description="Gradient steps per training round (paper: 1000)."
    )
    learning_starts: int = Field(
        1000, ge=0, description="Environment steps collected before the first gradient step."
    )
    eval_every: int = Field(
        20_000, ge=1, description="Evaluate on the task's test set every N env steps (paper: 20k)."
    )
    overlap: bool = Field(
        False,
        description="Collect the next round while this one trains, on another core. The next "
        "round's episodes then come from the actor before this round's updates (one round "
        "staler than the paper's synchronous schedule, which False keeps).",
    )
    test_set_size: int = Field(
        100,
        ge=1,
        le=10_000,
        description="Evaluation episodes: the first N (initial state, goal) pairs of the task's "
        "fixed test set (paper: 100).",
    )
    checkpoint_every: int = Field(
        20_000, ge=1, description="Write a resumable checkpoint every N env steps, and at the end."
    )


class GuidanceConfig(_Frozen):
    """The guide and its behaviour-cloning term (Bøhn et al., Sec. III-B and IV-A)."""

    guide: str | None = Field(
        None,
        description="Guide by import path, package.module:name; None takes the task's "
        "built-in guide.",
    )
    bc_weight: float = Field(
        2.0, ge=0.0, description="Weight of L_BC in the actor loss (paper: 2)."
    )
    linear_decay_steps: int = Field(
        500_000,
        ge=1,
        description="Method linear: env steps until the BC weight reaches 0 (paper: 500k).",
    )
    bc_term: bool = Field(
        True,
        description="Add the BC term; False with method qfilter is the paper's ablation "
        "'qfilter without BC' (critic initialisation only).",
    )
    init_critic_from_qg: bool | None = Field(
        None,
        description="Start the learner's critics as copies of Q^G (paper, Eq. 5). None: "
        "yes for qfilter, no otherwise; True with naive is the paper's other ablation.",
    )
    qg_collect_steps: int = Field(
        50_000, ge=1, description="Env steps of noisy guide rollouts that Q^G is fitted on."
    )
    qg_gradient_steps: int = Field(20_000, ge=0, description="Gradient steps fitting Q^G.")
    qg_noise_std: float = Field(
        0.2, ge=0.0, description="Gaussian noise on the guide's actions while gathering Q^G data."
    )
    qg_random_eps: float = Field(
        0.2, ge=0.0, le=1.0, description="Random-action probability while gathering Q^G data."
    )
    gain_scale: float = Field(1.0, ge=0.0, description="Guide proficiency: action gain scale.")
    noise_std: float = Field(0.0, ge=0.0, description="Guide proficiency: action noise std.")
    random_prob: float = Field(
        0.0, ge=0.0, le=1.0, description="Guide proficiency: probability of a random action."
    )


class SupervisorConfig(_Frozen):
    """The supervisor: the guide takes over near the edge of its estimated region of
    attraction (RoA) and keeps control until the state is well inside again (DESIGN.md).

    The settings every estimator shares. Each estimator adds its own in a subclass,
    registered by its ``estimator`` name (``register_supervisor_settings``); a run's
    ``supervisor`` section is the subclass its ``estimator`` names."""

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
        "fitted on such rollouts, above a threshold chosen the same way.",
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
        "the guide); 'state': the margin of the state alone. None: 'action' for 'model' "
        "with a lookahead, 'state' otherwise. The classifier can only judge the state.",
    )
    in_evaluation: bool = Field(
        True, description="Supervise the evaluation episodes too (the deployed system)."
    )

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
        (64, 64), min_length=1, description="'classifier': hidden layer widths of its MLP."
    )
    classifier_epochs: int = Field(
        100, ge=1, description="'classifier': passes over the fit states (Adam, batch 128)."
    )

    def cannot_judge_action(self) -> str | None:
        return (
            "the classifier estimate cannot judge actions (it predicts no step); "
            "set judge=state, or use estimator=value or model"
        )

    @model_validator(mode="after")
    def _widths_positive(self) -> ClassifierSupervisorConfig:
        if any(w <= 0 for w in self.classifier_hidden):
            raise ValueError("classifier_hidden: every layer width must be positive")
        return self


def _is_default(value: Any, default: Any) -> bool:
    """Whether a stored value is a field's default (JSON holds a tuple as a list)."""
    if isinstance(default, tuple) and isinstance(value, list):
        value = tuple(value)
    return bool(value == default)


def _other_estimators_setting(key: str, own: type[SupervisorConfig]) -> tuple[str, Any] | None:
    """``(estimator, default)`` when ``key`` is a setting of another estimator only."""
    if key in own.model_fields:
        return None
    for name, settings in SUPERVISOR_SETTINGS.items():
        if key in settings.model_fields:
            return name, settings.model_fields[key].default
    return None


def _section_error(key: str, message: str, value: Any) -> ValidationError:
    return ValidationError.from_exception_data(
        "SupervisorConfig",
        [{"type": PydanticCustomError("supervisor", message), "loc": (key,), "input": value}],
    )


def supervisor_section(value: Any, info: ValidationInfo) -> Any:
    """The settings of the estimator a ``supervisor`` section names, validated.

    A section stored by a version that kept every estimator's settings in one flat class
    still loads with the same meaning: another estimator's setting at its default is
    dropped; one that is not is refused, named. A section read from JSON is validated as
    JSON, strictly, as the REST API reads a spec (``false`` is not a number); one read
    from Python (``--set``, ``config.json`` once parsed) is validated lax."""
    if isinstance(value, SupervisorConfig):
        if SUPERVISOR_SETTINGS.get(value.estimator) is type(value):
            return value
        value = value.model_dump()
    if not isinstance(value, dict):
        return value  # refused, with its type, as a SupervisorConfig
    name = value.get("estimator", SupervisorConfig.model_fields["estimator"].default)
    settings = SUPERVISOR_SETTINGS.get(name) if isinstance(name, str) else None
    if settings is None:
        known = ", ".join(sorted(SUPERVISOR_SETTINGS))
        raise _section_error("estimator", f"{name!r} is not one of {known}", name)
    kept = {}
    for key, setting in value.items():
        other = _other_estimators_setting(key, settings)
        if other is None:
            kept[key] = setting
        elif not _is_default(setting, other[1]):
            message = f"a setting of estimator '{other[0]}', not of '{name}'"
            raise _section_error(key, message, setting)
    if info.mode == "json":
        return settings.model_validate_json(json.dumps(kept), strict=True)
    return settings.model_validate(kept)


def switched_supervisor(section: dict[str, Any], estimator: Any) -> dict[str, Any]:
    """A dumped ``supervisor`` section switched to ``estimator``: the shared settings kept,
    the new estimator's own at their defaults (so that overrides of them apply)."""
    settings = SUPERVISOR_SETTINGS.get(estimator) if isinstance(estimator, str) else None
    shared = {k: v for k, v in section.items() if k in SupervisorConfig.model_fields}
    if settings is None:
        return {**shared, "estimator": estimator}  # refused, named, when validated
    return {**settings.model_construct().model_dump(), **shared, "estimator": estimator}


class _RegisteredSettingsSchema:
    """The JSON schema of a ``supervisor`` section: any registered estimator's settings."""

    def __get_pydantic_json_schema__(
        self, core_schema: CoreSchema, handler: GetJsonSchemaHandler
    ) -> JsonSchemaValue:
        variants = [handler(s.__pydantic_core_schema__) for s in SUPERVISOR_SETTINGS.values()]
        return {"anyOf": variants}


SupervisorSection = Annotated[
    SerializeAsAny[SupervisorConfig],
    BeforeValidator(supervisor_section),
    _RegisteredSettingsSchema(),
]
"""A ``supervisor`` section: validated as, and dumped with, the settings of its estimator."""


class TrainConfig(_Frozen):
    """One training run: task, method, budget, seed and every component's settings."""

    task: str = Field("FetchReach-v4", min_length=1, description="Gymnasium environment id.")
    method: Literal["none", "linear", "naive", "qfilter"] = Field(
        "none",
        description="Guidance: 'none' is plain TD3 + HER; 'linear' always imitates the guide "
        "with a linearly decaying weight; 'naive' imitates where the learner's Q1 prefers "
        "the guide's action (Nair et al. 2018); 'qfilter' (the paper) imitates where the "
        "guide's own fitted Q^G prefers it.",
    )
    steps: int = Field(10_000, ge=1, description="Total environment steps of the run.")
    seed: int = Field(0, ge=0, description="Seeds networks, replay sampling and training episodes.")
    torch_threads: int = Field(
        1,
        ge=0,
        description="Threads torch may use for training; 0 lets torch decide. One is fastest "
        "for 400-300 networks at batch 100 on a 2-core machine (bench/throughput.py: 143 env "
        "steps/s with 1 thread, 77 with 2).",
    )
    td3: TD3Config = Field(default_factory=TD3Config)
    replay: ReplayConfig = Field(default_factory=ReplayConfig)
    exploration: ExplorationConfig = Field(default_factory=ExplorationConfig)
    schedule: ScheduleConfig = Field(default_factory=ScheduleConfig)
    guidance: GuidanceConfig = Field(default_factory=GuidanceConfig)
    supervisor: SupervisorSection = Field(default_factory=ModelSupervisorConfig)

    @property
    def uses_guide_q(self) -> bool:
        """Whether the run needs Q^G: for the filter, or to initialise its critics."""
        return self.method == "qfilter" or self.init_critic_from_qg

    @property
    def init_critic_from_qg(self) -> bool:
        flag = self.guidance.init_critic_from_qg
        return self.method == "qfilter" if flag is None else flag

    @classmethod
    def build(cls, data: dict[str, Any]) -> TrainConfig:
        """Validate ``data``; raise ConfigError with one line per bad field."""
        try:
            return cls.model_validate(data)
        except ValidationError as exc:
            raise ConfigError(_describe(exc)) from None

    def with_overrides(self, overrides: dict[str, Any]) -> TrainConfig:
        """Return a copy with dotted keys (``td3.gamma``) replaced, validated again."""
        data = self.model_dump()
        if "supervisor.estimator" in overrides:
            # The estimator first, in any order of the keys: its own settings come with it.
            estimator = overrides["supervisor.estimator"]
            if estimator != data["supervisor"]["estimator"]:
                data["supervisor"] = switched_supervisor(data["supervisor"], estimator)
        for dotted, value in overrides.items():
            node = data
            *parents, leaf = dotted.split(".")
            for part in parents:
                if not isinstance(node.get(part), dict):
                    raise ConfigError(f"unknown setting '{dotted}'")
                node = node[part]
            if leaf not in node:
                raise ConfigError(f"unknown setting '{dotted}'")
            node[leaf] = value
        return TrainConfig.build(data)


def _describe(exc: ValidationError) -> str:
    parts = []
    for err in exc.errors():
        where = ".".join(str(p) for p in err["loc"]) or "config"
        msg = err["msg"].removeprefix("Value error, ")
        if err["type"] == "extra_forbidden":
            msg = "unknown setting"
        parts.append(f"{where}: {msg}")
    return "; ".join(parts)
