"""The data-driven RoA estimates compared on held-out states: value threshold against classifier.

On each task, guide rollouts that start with up to ``perturb_steps`` random actions (as the
supervisor's calibration runs them, ``service.runs.roa_store.perturbed_states``) give labelled
states: recovered when the episode ends in success without entering the unsafe set. The
first ``--train`` of them calibrate the value threshold on ``V^G = Q^G(s, a_G)`` (Q^G from
the cache, or fitted with the default settings) and fit the classifier (which holds a
quarter of them out to choose its threshold on); the next ``--test`` are held out. Printed,
on the held-out states, per estimate and precision target: precision (share of the states
inside the estimate that the guide recovered), coverage (share of the recovered states
inside: 1 - conservatism) and the share inside; then, threshold-free, the ROC AUC of each
score (V^G or p) and the share recovered among the held-out states it ranks highest. Each
estimate is also calibrated on the first 200 training states only (the value calibration's
default budget) and on the first 1000 (the classifier's: ``--budgets``).

    python bench/roa_estimators.py --precision 0.9 0.8 0.7 0.6   # Push, PickAndPlace
    python bench/roa_estimators.py --tasks FetchPush-v4 --train 400 --test 200

The labelled states are cached in ``$SHEPHERD_CACHE/roa_bench`` (they cost most of the time).
"""

from __future__ import annotations

import argparse
import json
import time
from dataclasses import asdict
from pathlib import Path

import numpy as np
import torch

from agent.config import TrainConfig
from controllers.guides import resolve_guide
from controllers.tasks import GymTask
from service.runs.cache import cache_root
from service.runs.guide_q_store import load_or_fit
from service.runs.roa_store import perturbed_states
from supervisor.classifier_estimate import (
    ClassifierEstimate,
    ClassifierSettings,
    fit_network,
    probability_threshold,
    threshold_split,
)
from supervisor.estimate import Measured, measure
from supervisor.estimators.classifier import ClassifierSupervisorConfig, classifier_settings
from supervisor.value_estimate import calibrate_threshold


def auc(scores: np.ndarray, labels: np.ndarray) -> float:
    """ROC AUC by the rank-sum (Mann-Whitney) statistic, ties counted half."""
    order = np.argsort(scores, kind="stable")
    ranks = np.empty(len(scores))
    sorted_scores = scores[order]
    i = 0
    while i < len(scores):
        j = i
        while j + 1 < len(scores) and sorted_scores[j + 1] == sorted_scores[i]:
            j += 1
        ranks[order[i : j + 1]] = (i + j) / 2 + 1
        i = j + 1
    pos, neg = labels.sum(), (~labels).sum()
    if pos == 0 or neg == 0:
        return float("nan")
    return float((ranks[labels].sum() - pos * (pos + 1) / 2) / (pos * neg))


def labelled_states(
    cfg: TrainConfig, task: GymTask, n: int, perturb_steps: int
) -> tuple[dict, float]:
    """``n`` labelled states (cached) and the seconds they took to gather."""
    path = cache_root() / "roa_bench"
    path /= f"{cfg.task}-seed{cfg.seed}-perturb{perturb_steps}-{n}.npz"
    if path.exists():
        with np.load(path, allow_pickle=False) as data:
            return {k: data[k] for k in data.files}, float(data["seconds"])
    started = time.perf_counter()
    obs, goal, recovered = perturbed_states(
        task, resolve_guide(cfg.task), cfg.seed, n, perturb_steps
    )
    seconds = time.perf_counter() - started
    path.parent.mkdir(parents=True, exist_ok=True)
    np.savez(path, obs=obs, goal=goal, recovered=recovered, seconds=np.array(seconds))
    return {"obs": obs, "goal": goal, "recovered": recovered}, seconds


def top_precision(scores: np.ndarray, labels: np.ndarray, shares: tuple[float, ...]) -> list:
    """Of the ``share`` of the states with the highest scores, the share recovered: the
    precision an estimate built on this score would have at that size, were its threshold
    known exactly (threshold-free, like the AUC)."""
    order = np.argsort(-scores, kind="stable")
    return [float(labels[order[: max(1, round(q * len(labels)))]].mean()) for q in shares]


def row(name: str, target: float, m: Measured | None, extra: str = "") -> str:
    if m is None:
        return f"  {name:<24} {target:>6.2f}   no threshold reaches the target"
    return (
        f"  {name:<24} {target:>6.2f} {m.precision:>9.3f} {m.coverage:>9.3f} {m.inside:>7.3f}"
        f"{extra}"
    )


TOP_SHARES = (0.05, 0.1, 0.25, 0.5)

Split = tuple[np.ndarray, np.ndarray, np.ndarray]
"""``(obs, goal, recovered)``."""


def classifier_rows(
    name: str,
    train: Split,
    test: Split,
    targets: list[float],
    seed: int,
    settings: ClassifierSettings,
) -> tuple[list[dict], np.ndarray]:
    """As ``fit_classifier`` does it, with one fit for every target: the printed rows, and
    the probabilities of the held-out states."""
    obs, goal, y = train
    started = time.perf_counter()
    fit, held = threshold_split(len(y), settings.threshold_share, seed)
    net, _ = fit_network(obs[fit], goal[fit], y[fit], seed=seed, settings=settings)
    fit_seconds = time.perf_counter() - started
    accuracy = float(((net.probability(obs[fit], goal[fit]) >= 0.5) == y[fit]).mean())
    p_held = net.probability(obs[held], goal[held])
    rows = []
    for target in targets:
        try:
            cal = probability_threshold(p_held, y[held], target)
            m: Measured | None = measure(
                ClassifierEstimate(net, cal.threshold).margin(test[0], test[1]), test[2]
            )
            extra = f"  p >= {cal.threshold:.3f}"
        except ValueError:
            m, extra = None, ""
        print(row(name, target, m, extra))
        rows.append({"estimate": name, "target": target, "measured": m and asdict(m)})
    print(
        f"  ({name}: fitted on {len(fit)}, threshold on {len(held)}, fit accuracy "
        f"{accuracy:.3f}, {fit_seconds:.1f} s)"
    )
    return rows, net.probability(test[0], test[1])


def compare(
    task_id: str,
    seed: int,
    n_train: int,
    n_test: int,
    targets: list[float],
    perturb: int | None,
    budgets: list[int],
    extra_seeds: list[int],
) -> dict:
    settings = {
        "estimator": "classifier",
        **({} if perturb is None else {"perturb_steps": perturb}),
    }
    cfg = TrainConfig.build({"task": task_id, "seed": seed, "supervisor": settings})
    sc = cfg.supervisor
    # The section is the subclass its estimator names, which mypy cannot know.
    assert isinstance(sc, ClassifierSupervisorConfig)
    task = GymTask(task_id)
    guide = resolve_guide(task_id)
    data, seconds = labelled_states(cfg, task, n_train + n_test, sc.perturb_steps)
    n = n_train + n_test
    print(
        f"\n{task_id} (perturb_steps {sc.perturb_steps}): {n} labelled states in "
        f"{seconds:.0f} s ({seconds / n:.3f} s per episode); the guide recovers "
        f"{data['recovered'].mean():.3f} of them"
    )
    qg, qg_report = load_or_fit(cfg, task, task.info().shape, guide)
    print(f"  Q^G ({qg_report.cache}): {qg_report.cache_path}")
    obs, goal, y = data["obs"], data["goal"], data["recovered"].astype(bool)
    action = np.asarray(guide.act(obs, goal), np.float32)
    values = np.asarray(qg.q(obs.astype(np.float32), goal.astype(np.float32), action), np.float64)
    test = np.arange(n_train, n)
    out: dict = {
        "task": task_id,
        "perturb_steps": sc.perturb_steps,
        "states": n,
        "gather_seconds": seconds,
        "recovered": float(y.mean()),
        "rows": [],
        "scores": [],
    }
    print(f"  held out: {len(test)} states, of which the guide recovered {y[test].mean():.3f}")
    print(
        f"  {'estimate, states':<24} {'target':>6} {'precision':>9} {'coverage':>9} {'inside':>7}"
    )
    settings_c = classifier_settings(sc)
    scores: dict[str, np.ndarray] = {"value": values[test]}
    budgets_used = sorted({min(b, n_train) for b in budgets})
    for budget in budgets_used:
        train = np.arange(budget)
        for target in targets:
            try:
                cal = calibrate_threshold(values[train], y[train], target)
                m: Measured | None = measure(values[test] - cal.threshold, y[test])
                extra = f"  V^G >= {cal.threshold:.2f}"
            except ValueError:
                m, extra = None, ""
            print(row(f"value, {budget}", target, m, extra))
            out["rows"].append(
                {"estimate": f"value, {budget}", "target": target, "measured": m and asdict(m)}
            )
        fit_seeds = [seed, *(extra_seeds if budget == max(budgets_used) else [])]
        for fit_seed in fit_seeds:
            name = f"classifier, {budget}" + (f", seed {fit_seed}" if fit_seed != seed else "")
            rows, scores[name] = classifier_rows(
                name,
                (obs[:budget], goal[:budget], y[:budget]),
                (obs[test], goal[test], y[test]),
                targets,
                fit_seed,
                settings_c,
            )
            out["rows"] += rows
    print(
        "  threshold-free, held out: ROC AUC, and the share recovered among the top "
        + ", ".join(f"{q:.0%}" for q in TOP_SHARES)
        + " of the states by score"
    )
    for name, score in scores.items():
        tops = top_precision(score, y[test], TOP_SHARES)
        score_auc = auc(score, y[test])
        print(f"  {name:<24} AUC {score_auc:.3f}   top: " + " ".join(f"{t:.3f}" for t in tops))
        out["scores"].append({"score": name, "auc": score_auc, "top": tops})
    return out


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--tasks", nargs="+", default=["FetchPush-v4", "FetchPickAndPlace-v4"])
    parser.add_argument("--train", type=int, default=2000)
    parser.add_argument("--test", type=int, default=1000)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument(
        "--precision",
        type=float,
        nargs="+",
        default=[0.9, 0.6],
        help="precision targets (the supervisor's default is 0.9)",
    )
    parser.add_argument(
        "--perturb-steps",
        type=int,
        help="random actions before the guide takes over: up to this many "
        "(default: supervisor.perturb_steps, 20)",
    )
    parser.add_argument(
        "--budgets",
        type=int,
        nargs="+",
        default=[200, 1000, 2000],
        help="calibrate each estimate on the first N training states",
    )
    parser.add_argument(
        "--fit-seeds",
        type=int,
        nargs="*",
        default=[],
        help="refit the classifier of the largest budget with these seeds too "
        "(its split and initialisation; the data stay)",
    )
    parser.add_argument("--json", help="write the results here too")
    args = parser.parse_args()
    torch.set_num_threads(1)
    results = []
    for t in args.tasks:
        results.append(
            compare(
                t,
                args.seed,
                args.train,
                args.test,
                args.precision,
                args.perturb_steps,
                args.budgets,
                args.fit_seeds,
            )
        )
    if args.json:
        Path(args.json).write_text(json.dumps(results, indent=2))


if __name__ == "__main__":
    main()
