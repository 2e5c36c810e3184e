"""Typed, frozen configuration for the learner.

One schema serves the CLI (``--set section.field=value``), the run directory
(``config.json``), the REST API and the job store. Every field carries
its default and the reason for it; a bad value fails when the config is built,
with a message that names the field.
"""

from __future__ import annotations

from typing import Any, Literal

from pydantic import (
    BaseModel,
    ConfigDict,
    Field,
    ValidationError,
    field_validator,
    model_validator,
)

from agent import guidance
from agent.supervisor_config import SUPERVISOR_SETTINGS, default_supervisor
from agent.supervisor_section import SupervisorSection, switched_supervisor
from controllers.registry import default_estimator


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
        (400, 300),
        min_length=1,
        description="Hidden layer widths of actor and critics (paper).",
        # What _widths_positive checks, for the JSON schema (its message stays the same).
        json_schema_extra={"items": {"type": "integer", "minimum": 1}},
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
    eval_unsupervised: bool = Field(
        True,
        description="With the supervisor on (and judging the evaluations), each evaluation "
        "also runs the test set with the policy alone: success_rate_unsupervised and its unsafe "
        "episodes beside the supervised figures. It costs a second pass over the test set, "
        "test_set_size episodes without the supervisor's judgements.",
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
    allow_unsafe_guide: bool = Field(
        False,
        description="Train under the supervisor with a guide that is unsafe on its own on the "
        "test set (refused otherwise).",
    )
    noise_std: float = Field(0.0, ge=0.0, description="Guide proficiency: action noise std.")
    random_prob: float = Field(
        0.0, ge=0.0, le=1.0, description="Guide proficiency: probability of a random action."
    )


def _method_help() -> str:
    return f"Guidance, a method of agent.guidance: {guidance.describe_methods()}."


def _method_schema(schema: dict[str, Any]) -> None:
    """The methods registered when the schema is generated: an enum, and their help."""
    schema.update(enum=list(guidance.method_names()), description=_method_help())


class TrainConfig(_Frozen):
    """One training run: task, method, budget, seed and every component's settings."""

    # What _precision_needs_compiled refuses, as JSON Schema says it: bf16 with the eager
    # update named (bf16 alone brings the compiled update).
    model_config = ConfigDict(
        json_schema_extra={
            "not": {
                "required": ["td3_precision", "td3_update"],
                "properties": {
                    "td3_precision": {"const": "bf16"},
                    "td3_update": {"const": "eager"},
                },
            }
        }
    )

    task: str = Field("FetchReach-v4", min_length=1, description="Gymnasium environment id.")
    method: str = Field(
        "none",
        description=_method_help() + f" Default: none, or {guidance.GUIDED_DEFAULT_METHOD} "
        "when the spec names a guide (guidance.guide).",
        json_schema_extra=_method_schema,
    )
    steps: int = Field(10_000, ge=1, description="Total environment steps of the run.")
    seed: int = Field(
        0,
        ge=0,
        # A fuzzed 10**30 would fail only once the run starts (torch's seed is 64 bits).
        # At most 2**53 - 1: a JSON reader of doubles (the browser) reads it exactly, and
        # the schema's bound, a double, says it exactly.
        le=2**53 - 1,
        description="Seeds networks, replay sampling and training episodes.",
    )
    torch_threads: int = Field(
        1,
        ge=0,
        description="Threads torch may use in the run, its fits before training included; 0 "
        "lets torch decide. One is fastest for these networks on a 2-core machine, and two "
        "threads' waiting slows a loaded one several-fold (a FetchReach Q^G fit: 234 s with "
        "2 threads, 95 s with 1).",
    )
    td3_update: Literal["eager", "compiled"] = Field(
        "eager",
        description="How the TD3 update runs: 'eager' (torch ops one by one) or 'compiled' "
        "(forward, backward, Adam and polyak as one torch.compile graph; the same maths, "
        "compiled once per process, when the learner is built: 20 s to 2 min on a 2-core "
        "machine for its first process, about 10 s for later ones, which read inductor's "
        "cache in $SHEPHERD_CACHE/inductor). It changes rounding only, not what is "
        "learned, so Q^G's cache key leaves it out; eager keeps seeded runs repeating their "
        "metrics exactly.",
    )
    td3_precision: Literal["fp32", "bf16"] = Field(
        "fp32",
        description="Number format of the compiled update's matrix products: 'fp32', or "
        "'bf16' (bfloat16 through autocast; weights, gradients, Adam and losses stay "
        "float32). Runs in the compiled update: bf16 brings td3_update 'compiled' unless the "
        "spec names the eager one, which is refused. bf16 changes what is learned (on FetchPush, "
        "2 seeds, test success up to 0.20 from fp32's at an evaluation; agent/README.md), so "
        "a run resumes only with its own.",
    )
    tensorboard: bool = Field(
        True,
        description="Also write every metrics row as TensorBoard scalars (KIND/FIELD tags at "
        "the row's env steps) in an event file in the run directory, rebuilt from "
        "metrics.jsonl when a process starts training it, so that `tensorboard --logdir "
        "runs/` shows the runs side by side. The training loop hands each row to the writer's "
        "thread: 2.3 ms for a FetchPush round's 19 scalars, against an 11 s round "
        "(bench/tensorboard_cost.py).",
    )
    td3: TD3Config = Field(default_factory=TD3Config)
    replay: ReplayConfig = Field(default_factory=ReplayConfig)
    exploration: ExplorationConfig = Field(default_factory=ExplorationConfig)
    schedule: ScheduleConfig = Field(default_factory=ScheduleConfig)
    guidance: GuidanceConfig = Field(default_factory=GuidanceConfig)
    supervisor: SupervisorSection = Field(default_factory=default_supervisor)

    @model_validator(mode="after")
    def _guided_default_method(self) -> TrainConfig:
        """A spec that names a guide and no method trains with the guided default. (After
        validation, by the fields given: a validator before it would make a strict JSON
        validation lax.)"""
        if "method" not in self.model_fields_set and self.guidance.guide is not None:
            object.__setattr__(self, "method", guidance.GUIDED_DEFAULT_METHOD)  # frozen
            self.model_fields_set.add("method")
        return self

    @model_validator(mode="after")
    def _task_default_estimator(self) -> TrainConfig:
        """A supervised spec that names no estimator uses the one its task's registry
        entry names (the best measured there: the model's level set on CartPoleGoal, the
        risk critic on the Fetch tasks). Chosen once: the choice is then a field given,
        so a stored run keeps its estimator whatever the registry says later."""
        section = self.supervisor
        if not section.enabled or "estimator" in section.model_fields_set:
            return self
        name = default_estimator(self.task)
        if name != section.estimator and name in SUPERVISOR_SETTINGS:
            switched = switched_supervisor(section.model_dump(), name)
            section = SUPERVISOR_SETTINGS[name].model_validate(switched)
            object.__setattr__(self, "supervisor", section)  # frozen
        section.model_fields_set.add("estimator")
        return self

    @model_validator(mode="after")
    def _precision_needs_compiled(self) -> TrainConfig:
        """bf16 runs in the compiled update only: a spec that asks for it and names no
        update gets the compiled one; one that names the eager update is refused."""
        if self.td3_precision == "fp32" or self.td3_update == "compiled":
            return self
        if "td3_update" in self.model_fields_set:
            raise ValueError(f"td3_precision '{self.td3_precision}' needs td3_update 'compiled'")
        object.__setattr__(self, "td3_update", "compiled")  # frozen
        self.model_fields_set.add("td3_update")
        return self

    @field_validator("method")
    @classmethod
    def _registered_method(cls, method: str) -> str:
        guidance.method_of(method)  # an unknown one raises, listing the registered ones
        return method

    @property
    def fallback_guide(self) -> str | None:
        """The import path of the guide that takes over under the supervisor: its own
        setting, else the run's guide; None means the task's built-in guide."""
        return self.supervisor.guide or self.guidance.guide

    @property
    def uses_guide_q(self) -> bool:
        """Whether the run needs Q^G: for the filter, or to initialise its critics."""
        return guidance.method_of(self.method).needs_guide_q or self.init_critic_from_qg

    @property
    def init_critic_from_qg(self) -> bool:
        flag = self.guidance.init_critic_from_qg
        return guidance.method_of(self.method).init_critic_from_qg if flag is None else flag

    @classmethod
    def build(cls, data: dict[str, Any]) -> TrainConfig:
        """Validate ``data``; raise ConfigError with one line per bad field."""
        try:
            return cls.model_validate(data)
        except ValidationError as exc:
            raise ConfigError(_describe(exc)) from None

    def with_overrides(self, overrides: dict[str, Any]) -> TrainConfig:
        """Return a copy with dotted keys (``td3.gamma``) replaced, validated again. A config
        that named no method stays without one, so a guide named here brings the guided
        default (``_guided_default_method``)."""
        data = self.model_dump()
        if "method" not in self.model_fields_set and "method" not in overrides:
            del data["method"]
        if "td3_update" not in self.model_fields_set and "td3_update" not in overrides:
            del data["td3_update"]  # still unnamed: td3_precision may bring 'compiled'
        # The estimator first, in any order of the keys: its own settings come with it.
        estimator = self._estimator_with(overrides)
        if estimator is None:
            del data["supervisor"]["estimator"]  # still unnamed: the default decides later
        elif estimator != data["supervisor"]["estimator"]:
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

    def _estimator_with(self, overrides: dict[str, Any]) -> Any:
        """The estimator after ``overrides``: the one they name, else the one this config
        named, else (for a run they make supervised) its task's default, so that overrides
        of that estimator's own settings apply; None while nothing names one."""
        if "supervisor.estimator" in overrides:
            return overrides["supervisor.estimator"]
        if "estimator" in self.supervisor.model_fields_set:
            return self.supervisor.estimator
        if overrides.get("supervisor.enabled", self.supervisor.enabled) is True:
            return default_estimator(str(overrides.get("task", self.task)))
        return None


def _describe(exc: ValidationError) -> str:
    parts = []
    for err in exc.errors():
        where = ".".join(str(p) for p in err["loc"]) or "config"
        msg = err["msg"].removeprefix("Value error, ")
        if err["type"] == "extra_forbidden":
            msg = "unknown setting"
        parts.append(f"{where}: {msg}")
    return "; ".join(parts)
