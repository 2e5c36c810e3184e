"""The estimator 'risk': a learned critic ``Q_risk(s, a)`` of the chance that doing the
learner's action and then following the guide ends unsafe; the guide takes over when it
exceeds ``eps`` (``supervisor.risk``).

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
from typing import Any

import numpy as np

from agent.progress import FITTING_RISK, RISK_HELD_OUT, RISK_ROLLOUTS, ProgressFn
from agent.supervisor_config import RiskSupervisorConfig, SupervisorConfig
from controllers.guides import Guide
from supervisor.estimate import RoAEstimate
from supervisor.kinds.registry import ESTIMATE_VERSION, FitContext, Fitted, RunFile, stored_record
from supervisor.kinds.store import read_arrays, write_arrays
from supervisor.kinds.wire import layer_count, number
from supervisor.lyapunov import EstimateError
from supervisor.risk import RiskEstimate, RiskNet, Threshold, Transitions, choose_eps
from supervisor.risk import held_out_pairs as pairs_of

RISK_FILE = "supervisor_risk.npz"
RISK_DATA_FILE = "supervisor_risk_data.npz"
RISK_TAKEOVER_MARGIN = 0.0
"""The guide takes over when ``Q_risk(s, a) > eps``: a margin ``1 - Q_risk / eps`` below 0."""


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
    online_only = ("risk_online_steps", "risk_buffer")
    fit_settings = {k: v for k, v in sc.model_dump().items()
                    if k.startswith("risk_") and k not in online_only}  # fmt: skip
    depends_on = {
        "task": ctx.env_id,
        "guide": ctx.guide.name,
        "proficiency": asdict(ctx.guide.proficiency),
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
    from supervisor.risk_learner import RiskSettings

    return RiskSettings(gamma=sc.risk_gamma, hidden=sc.risk_hidden, batch_size=sc.risk_batch_size)


def fit_and_choose(
    ctx: FitContext, sc: RiskSupervisorConfig
) -> tuple[RiskNet, Transitions, RiskReport]:
    """Gather, fit and choose ``eps``; uncached."""
    from controllers.tasks import GymTask
    from supervisor.risk_learner import fit_risk
    from supervisor.risk_rollouts import RolloutPlan, held_out_rollouts, rollouts_for_steps

    env = GymTask(ctx.env_id)
    plan = RolloutPlan(sc.risk_perturb_start, sc.risk_perturb_steps, sc.risk_noise_std)
    started = time.perf_counter()
    bar = _Counted(ctx.progress, RISK_ROLLOUTS, sc.risk_collect_steps)
    episodes = rollouts_for_steps(env, ctx.guide, ctx.seed, sc.risk_collect_steps, plan,
                                  bar.update)  # fmt: skip
    bar = _Counted(ctx.progress, RISK_HELD_OUT, sc.risk_eval_episodes)
    held, guide_from = held_out_rollouts(env, ctx.guide, ctx.seed, sc.risk_eval_episodes,
                                         plan, bar.update)  # fmt: skip
    gathered = time.perf_counter()
    data = Transitions.of_episodes(episodes)
    bar = _Counted(ctx.progress, FITTING_RISK, sc.risk_gradient_steps)
    learner, losses = fit_risk(data, ctx.guide, _learning(sc), sc.risk_gradient_steps,
                               ctx.seed, bar.update)  # fmt: skip
    net = learner.net()
    pairs, violation = pairs_of(held, guide_from)
    try:
        threshold = choose_eps(net.risk(pairs.obs, pairs.goal, pairs.action), violation,
                               sc.risk_recall)  # fmt: skip
    except ValueError as exc:
        raise EstimateError(f"risk critic for {ctx.env_id}: {exc}") from None
    report = RiskReport(
        threshold=threshold,
        fit_episodes=len(episodes),
        fit_steps=len(data),
        fit_unsafe_episodes=sum(e.violated for e in episodes),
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
    stored = ctx.cache.read_json(names[0])
    if stored is not None and all(ctx.cache.file(n).exists() for n in names[1:]):
        report = RiskReport.from_report({**stored, "cache": "hit", "cache_path": path})
        net = RiskNet.from_arrays(read_arrays(ctx.cache.file(names[1])))
        return net, Transitions.from_arrays(read_arrays(ctx.cache.file(names[2]))), report
    net, data, report = fit_and_choose(ctx, sc)
    report = replace(report, cache_path=path)
    ctx.cache.write_arrays(names[1], net.to_arrays())
    ctx.cache.write_arrays(names[2], data.to_arrays())
    ctx.cache.write_json(names[0], report.cached())
    return net, data, report


class RiskKind:
    name = "risk"
    settings = RiskSupervisorConfig
    wire_fields = frozenset({"eps"})

    def load_or_fit(
        self, ctx: FitContext, settings: SupervisorConfig, run_dir: Path | None
    ) -> Fitted:
        assert isinstance(settings, RiskSupervisorConfig)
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
            from supervisor.risk_learner import OnlineRisk

            estimate.online = OnlineRisk(estimate, data, _learning(settings),
                                         settings.risk_online_steps, settings.risk_buffer,
                                         ctx.seed)  # fmt: skip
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
            raise ValueError(f"workers estimate with the built-in guide of {env_id} only")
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
    layers = layer_count(arrays)
    expected = {f"{k}{i}" for k in "wb" for i in range(layers)} | {"mean", "std"}
    if layers == 0 or set(arrays) != expected:
        missing, extra = sorted(expected - set(arrays)), sorted(set(arrays) - expected)
        raise ValueError(f"the risk critic's arrays are not an MLP: missing {missing}, "
                         f"extra {extra}")  # fmt: skip
    for name, a in arrays.items():
        if a.dtype.kind != "f" or not np.isfinite(a).all():
            raise ValueError(f"the risk critic's array '{name}' is not finite floats")
    width = arrays["mean"].shape
    if len(width) != 1 or width[0] < 1 or arrays["std"].shape != width:
        raise ValueError("the risk critic's mean and std are not two vectors of one size")
    if not (arrays["std"] > 0).all():
        raise ValueError("the risk critic's std is not positive")
    heads, size = arrays["w0"].shape[0] if arrays["w0"].ndim == 3 else -1, width[0]
    if heads < 1:
        raise ValueError(f"the risk critic's w0 has shape {arrays['w0'].shape}, not "
                         "[heads, in, out]")  # fmt: skip
    for i in range(layers):
        w, b = arrays[f"w{i}"], arrays[f"b{i}"]
        out = 1 if i == layers - 1 else (w.shape[2] if w.ndim == 3 else -1)
        if w.shape != (heads, size, out) or b.shape != (heads, 1, out) or out < 1:
            raise ValueError(f"the risk critic's layer {i} has shapes {w.shape} and "
                             f"{b.shape}: no chain")  # fmt: skip
        size = out
