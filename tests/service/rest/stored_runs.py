"""Jobs in a service's store with metrics files as a run writes them, but no training: the
dashboard's tests at scale draw what these say."""

from __future__ import annotations

import json
from typing import Any

import numpy as np

from agent.config import TrainConfig
from agent.run_dir import RunDirectory
from service.runner import run_dir_of
from tests.service.live import ThreadServer


def learning_curve(seed: int, skill: float, steps: np.ndarray) -> np.ndarray:
    """A plausible success rate: rising with the steps, noisy by seed, in [0, 1]."""
    rng = np.random.default_rng(seed)
    rise = 1.0 / (1.0 + np.exp(-(steps / steps[-1] - 0.5 / skill) * 10))
    return np.clip(rise + rng.normal(0, 0.06, len(steps)), 0.0, 1.0).round(3)


def run_rows(spec: dict[str, Any], skill: float) -> list[dict[str, Any]]:
    """Metrics rows as a run writes them: a train row a round, an eval row every
    ``eval_every`` env steps (the linear filter's fraction and BC loss where it has them;
    takeovers and violations where it is supervised)."""
    steps, sched = int(spec["steps"]), spec["schedule"]
    seed, supervised = int(spec["seed"]), bool(spec["supervisor"]["enabled"])
    rounds = np.arange(sched["train_every"], steps + 1, sched["train_every"])
    rng = np.random.default_rng(100 + seed)
    rows: list[dict[str, Any]] = []
    violations = 0
    evals = dict(
        zip(
            range(sched["eval_every"], steps + 1, sched["eval_every"]),
            learning_curve(
                seed, skill, np.arange(sched["eval_every"], steps + 1, sched["eval_every"])
            ),
            strict=True,
        )
    )
    for i, at in enumerate(rounds):
        row: dict[str, Any] = {
            "kind": "train",
            "round": i + 1,
            "env_steps": int(at),
            "wall_time": round(at / 400, 3),
            "steps_per_second": 400.0,
        }
        if spec["method"] == "linear":
            row["bc_loss"] = round(float(0.4 * np.exp(-at / steps * 3) + rng.uniform(0, 0.02)), 5)
            row["qfilter_fraction"] = 1.0
        if supervised:
            row["takeover_fraction"] = round(
                float(0.5 * np.exp(-at / steps * 4) * rng.uniform(0.8, 1.2)), 4
            )
            violations += int(rng.random() < 0.3 * (1 - at / steps))
            row["safety_violations"] = 0
            row["safety_violations_total"] = violations
        rows.append(row)
        if int(at) in evals:
            rows.append(
                {
                    "kind": "eval",
                    "env_steps": int(at),
                    "wall_time": row["wall_time"],
                    "success_rate": float(evals[int(at)]),
                    "episodes": 10,
                }
            )
    return rows


def store_job(server: ThreadServer, spec: dict[str, Any], status: str, skill: float) -> str:
    """A job in the service's store, its metrics written into its run folder."""
    with server.client() as client:
        job = client.post("/jobs", json={**spec, "workers": 0}).json()
    run = RunDirectory.create(
        run_dir_of(server.settings.data_dir, job["id"]), TrainConfig.build(spec)
    )
    run.metrics_path.write_text("".join(json.dumps(r) + "\n" for r in run_rows(spec, skill)))
    if status != "queued":
        store = server.server.config.app.state.store
        assert store.transition(job["id"], ("queued",), status)
    return str(job["id"])
