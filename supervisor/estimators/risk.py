"""The estimator 'risk': a learned critic ``Q_risk(s, a)`` of the chance that doing the
learner's action and then following the guide ends unsafe; the guide takes over when it
exceeds ``eps`` (``supervisor.risk_critic``); its settings, ``RiskSupervisorConfig``.

Fitted on perturbed guide rollouts (``supervisor.risk_rollouts``), ``eps`` chosen on more of
them held out, and cached in ``$SHEPHERD_CACHE/roa/risk-KEY.{json,npz}`` (report; weights
and the fit's transitions) under the task, the guide, the seed and every setting the fit
reads. A run keeps the first fit's weights in ``supervisor_risk.npz`` and the transitions
in ``supervisor_risk_data.npz``; its online updates live in its checkpoint. Workers
receive the weights as raw arrays and run them in numpy."""

from __future__ import annotations

import hashlib
import json
import time
from dataclasses import asdict, dataclass, replace
from pathlib import Path
from typing import Any, Literal

import numpy as np
from pydantic import Field, model_validator

from agent.progress import FITTING_RISK, RISK_HELD_OUT, RISK_ROLLOUTS, ProgressFn
from agent.supervisor_config import SupervisorConfig
from controllers.guides import Guide, identity
from supervisor.estimate import RoAEstimate
from supervisor.estimators.registry import (
    ESTIMATE_VERSION,
    FitContext,
    Fitted,
    RunFile,
    stored_record,
)
from supervisor.estimators.store import Fit, read_arrays, write_arrays
from supervisor.estimators.wire import check_network, number
from supervisor.lyapunov import EstimateError
from supervisor.risk_critic import RiskEstimate, RiskNet, Threshold, Transitions, choose_eps
from supervisor.risk_critic import held_out_pairs as pairs_of

RISK_FILE = "supervisor_risk.npz"
RISK_DATA_FILE = "supervisor_risk_data.npz"
RISK_TAKEOVER_MARGIN = 0.0
"""The guide takes over when ``Q_risk(s, a) > eps``: a margin ``1 - Q_risk / eps`` below 0."""


class RiskSupervisorConfig(SupervisorConfig):
    """'risk': Q_risk(s, a), the discounted probability that an unsafe predicate fires when
    doing a and then following the guide, fitted by policy evaluation of the guide on
    perturbed guide rollouts and updated online from every training transition (Recovery
    RL, Thananjeyan et al. 2021). The guide takes over when Q_risk(s, a) > eps."""

    summary = (
        "a learned critic Q_risk(s, a) of the chance that doing the learner's action and then "
        "following the guide ends unsafe; the guide takes over when it exceeds eps."
    )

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
    risk_min_unsafe: int = Field(
        10,
        ge=0,
        description="'risk': the fewest unsafe perturbed rollouts the first fit may learn "
        "from; with fewer the critic ranks no action above another (a task's fit that saw 6 "
        "of 200 flagged most of what it judged), and the run is refused, naming what to raise.",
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


@dataclass(frozen=True)
class RiskReport:
    """The first fit, and how its ``eps`` judged held-out perturbed rollouts."""

    threshold: Threshold
    fit_episodes: int
    fit_steps: int
    fit_unsafe_episodes: int
    fit_cost_steps: int
    gradient_steps: int
    fit_loss: float
    held_out_episodes: int
    held_out_unsafe_episodes: int
    gather_seconds: float
    fit_seconds: float
    cache: str
    cache_path: str

    def describe(self) -> str:
        t = self.threshold
        return (
            f"risk critic ({self.cache}): the guide takes over when Q_risk(s, a) > {t.eps:.3f}; "
            f"fitted on {self.fit_steps} steps of {self.fit_episodes} perturbed guide rollouts "
            f"({self.fit_unsafe_episodes} unsafe); on {self.held_out_episodes} held out "
            f"({self.held_out_unsafe_episodes} unsafe, {t.pairs} pairs): precision "
            f"{t.precision:.2f}, recall {t.recall:.2f}, flags {t.flagged:.2f} of the pairs"
        )

    def cached(self) -> dict[str, Any]:
        """What the cache keeps: the report without where it came from."""
        fields = asdict(self)
        del fields["cache"], fields["cache_path"]
        return fields

    def to_json(self) -> dict[str, Any]:
        report = {**self.cached(), "cache": self.cache, "cache_path": self.cache_path}
        return {"estimator": "risk", "report": report}

    @classmethod
    def from_report(cls, r: dict[str, Any]) -> RiskReport:
        return cls(
            threshold=Threshold(**r["threshold"]),
            **{k: r[k] for k in cls.__dataclass_fields__ if k != "threshold"},
        )


def risk_key(ctx: FitContext, sc: RiskSupervisorConfig) -> str:
    # What does not change the first fit: the online updates, and the refusal's threshold.
    online_only = ("risk_online_steps", "risk_buffer", "risk_min_unsafe")
    fit_settings = {
        k: v for k, v in sc.model_dump().items() if k.startswith("risk_") and k not in online_only
    }
    depends_on = {
        "task": ctx.env_id,
        **identity(ctx.guide),
        "seed": ctx.seed,
        "settings": fit_settings,
        "version": ESTIMATE_VERSION,
        "unsafe_predicates": _predicate_names(ctx.env_id),
    }
    return hashlib.sha256(json.dumps(depends_on, sort_keys=True).encode()).hexdigest()[:20]


def _predicate_names(env_id: str) -> list[str]:
    from controllers.registry import unsafe_predicates

    return sorted(unsafe_predicates(env_id))


def _learning(sc: RiskSupervisorConfig) -> Any:
    from supervisor.risk_fit import RiskSettings

    return RiskSettings(gamma=sc.risk_gamma, hidden=sc.risk_hidden, batch_size=sc.risk_batch_size)


def fit_and_choose(
    ctx: FitContext, sc: RiskSupervisorConfig
) -> tuple[RiskNet, Transitions, RiskReport]:
    """Gather, fit and choose ``eps``; uncached."""
    from controllers.tasks import GymTask
    from supervisor.risk_fit import fit_risk
    from supervisor.risk_rollouts import RolloutPlan, held_out_rollouts, rollouts_for_steps

    env = GymTask(ctx.env_id)
    plan = RolloutPlan(sc.risk_perturb_start, sc.risk_perturb_steps, sc.risk_noise_std)
    started = time.perf_counter()
    bar = _Counted(ctx.progress, RISK_ROLLOUTS, sc.risk_collect_steps)
    episodes = rollouts_for_steps(env, ctx.guide, ctx.seed, sc.risk_collect_steps, plan, bar.update)
    bar = _Counted(ctx.progress, RISK_HELD_OUT, sc.risk_eval_episodes)
    held, guide_from = held_out_rollouts(
        env, ctx.guide, ctx.seed, sc.risk_eval_episodes, plan, bar.update
    )
    gathered = time.perf_counter()
    unsafe = sum(e.violated for e in episodes)
    if unsafe < sc.risk_min_unsafe:
        raise EstimateError(
            f"risk critic for {ctx.env_id}: the guide's perturbed rollouts found {unsafe} unsafe "
            f"of {len(episodes)}, too few to rank actions by (supervisor.risk_min_unsafe: "
            f"{sc.risk_min_unsafe}); "
            f"perturb more: raise supervisor.risk_collect_steps (now {sc.risk_collect_steps}), "
            f"risk_perturb_steps ({sc.risk_perturb_steps}) or risk_noise_std ({sc.risk_noise_std})"
        )
    data = Transitions.of_episodes(episodes)
    bar = _Counted(ctx.progress, FITTING_RISK, sc.risk_gradient_steps)
    learner, losses = fit_risk(
        data, ctx.guide, _learning(sc), sc.risk_gradient_steps, ctx.seed, bar.update
    )
    net = learner.net()
    pairs, violation = pairs_of(held, guide_from)
    try:
        risk = net.risk(pairs.obs, pairs.goal, pairs.action)
        threshold = choose_eps(risk, violation, sc.risk_recall)
    except ValueError as exc:
        raise EstimateError(f"risk critic for {ctx.env_id}: {exc}") from None
    report = RiskReport(
        threshold=threshold,
        fit_episodes=len(episodes),
        fit_steps=len(data),
        fit_unsafe_episodes=unsafe,
        fit_cost_steps=int(data.cost.sum()),
        gradient_steps=sc.risk_gradient_steps,
        fit_loss=losses[-1] if losses else 0.0,
        held_out_episodes=len(held),
        held_out_unsafe_episodes=sum(e.violated for e in held),
        gather_seconds=round(gathered - started, 1),
        fit_seconds=round(time.perf_counter() - gathered, 1),
        cache="miss",
        cache_path="",
    )
    return net, data, report


class _Counted:
    """Counts a fit's steps into its phase (``agent.progress``): the CLI draws a bar of
    it, the service a phase in the job's progress."""

    def __init__(self, progress: ProgressFn, phase: str, total: int) -> None:
        self.progress, self.phase, self.total, self.done = progress, phase, total, 0
        progress(phase, 0, total)

    def update(self, n: int) -> None:
        self.done += n
        self.progress(self.phase, min(self.done, self.total), self.total)


def load_or_fit_risk(
    ctx: FitContext, sc: RiskSupervisorConfig
) -> tuple[RiskNet, Transitions, RiskReport]:
    """The first fit from the cache, or fitted and cached there."""
    key = risk_key(ctx, sc)
    names = f"risk-{key}.json", f"risk-{key}.npz", f"risk-{key}-data.npz"
    path = str(ctx.cache.file(names[0]))

    def load(
        stored: dict[str, Any], arrays: list[dict[str, np.ndarray]]
    ) -> tuple[RiskNet, Transitions, RiskReport]:
        report = RiskReport.from_report({**stored, "cache": "hit", "cache_path": path})
        return RiskNet.from_arrays(arrays[0]), Transitions.from_arrays(arrays[1]), report

    def fit() -> Fit[tuple[RiskNet, Transitions, RiskReport]]:
        net, data, report = fit_and_choose(ctx, sc)
        report = replace(report, cache_path=path)
        return (net, data, report), report.cached(), [net.to_arrays(), data.to_arrays()]

    return ctx.cache.cached(names[0], load, fit, arrays=names[1:])


class RiskKind:
    name = "risk"
    settings = RiskSupervisorConfig
    wire_fields = frozenset({"eps"})

    def load_or_fit(
        self, ctx: FitContext, settings: RiskSupervisorConfig, run_dir: Path | None
    ) -> Fitted:
        record = stored_record(run_dir)
        files = None if run_dir is None else (run_dir / RISK_FILE, run_dir / RISK_DATA_FILE)
        if record is not None and files is not None and all(f.exists() for f in files):
            report = self.read_report(record)
            net = RiskNet.from_arrays(read_arrays(files[0]))
            data = Transitions.from_arrays(read_arrays(files[1]))
        else:
            net, data, report = load_or_fit_risk(ctx, settings)
        estimate = RiskEstimate(net, ctx.guide, report.threshold.eps)
        if settings.risk_online_steps > 0:
            from supervisor.risk_fit import OnlineRisk

            estimate.online = OnlineRisk(
                estimate,
                data,
                _learning(settings),
                settings.risk_online_steps,
                settings.risk_buffer,
                ctx.seed,
            )
        keep = (
            RunFile(RISK_FILE, lambda path: write_arrays(path, net.to_arrays())),
            RunFile(RISK_DATA_FILE, lambda path: write_arrays(path, data.to_arrays())),
        )
        return Fitted(estimate, report, RISK_TAKEOVER_MARGIN, keep)

    def describe(
        self, estimate: RoAEstimate, env_id: str, guide: Guide
    ) -> tuple[dict[str, Any], dict[str, np.ndarray]] | None:
        if not isinstance(estimate, RiskEstimate):
            return None
        if estimate.guide != guide:
            raise ValueError(f"the estimate is of guide {estimate.guide}, not of {guide.name}")
        return {"eps": estimate.eps}, estimate.net.to_arrays()

    def check_wire(
        self, fields: dict[str, Any], arrays: dict[str, np.ndarray], judge_action: bool
    ) -> dict[str, Any]:
        eps = number(fields, "eps")
        if not 0.0 < eps < 1.0:
            raise ValueError(f"eps {eps} is not a probability in (0, 1)")
        check_risk_arrays(arrays)
        return {"eps": eps}

    def rebuild(
        self, fields: dict[str, Any], arrays: dict[str, np.ndarray], env_id: str, guide: Guide
    ) -> RoAEstimate:
        return RiskEstimate(RiskNet.from_arrays(arrays), guide, fields["eps"])

    def prepare_worker(self) -> None:
        pass

    def read_report(self, record: dict[str, Any]) -> RiskReport:
        return RiskReport.from_report(record["report"])


RISK = RiskKind()


def check_risk_arrays(arrays: dict[str, np.ndarray]) -> None:
    """The arrays form two heads of an MLP from ``len(mean)`` inputs to one logit each."""
    check_network(arrays, "the risk critic", heads=True)
