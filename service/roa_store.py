"""RoA estimates for a job: estimated once per (task model and guide, estimator settings), cached.

As Q^G: the cache lives in ``$SHEPHERD_CACHE/roa`` under a key hashed from everything
the estimate depends on, and each supervised run keeps its own copy (``roa.json``), so a
resume never depends on the cache.
"""

from __future__ import annotations

import hashlib
import json
import os
from dataclasses import asdict
from pathlib import Path
from typing import Any

from agent.config import SupervisorConfig
from service.guide_q_store import cache_dir as guide_q_cache_dir
from supervisor.estimate import LevelSetEstimate
from supervisor.lyapunov import LyapunovSettings, estimate_level_set
from supervisor.models import model_problem

ESTIMATE_VERSION = 1
"""Raised whenever the estimator's code changes what it computes."""


def cache_dir() -> Path:
    return guide_q_cache_dir().parent / "roa"


def settings_of(cfg: SupervisorConfig) -> LyapunovSettings:
    return LyapunovSettings(
        starts=cfg.starts,
        check_samples=cfg.check_samples,
        conservatism_samples=cfg.conservatism_samples,
    )


def cache_key(env_id: str, fingerprint: str, settings: LyapunovSettings) -> str:
    depends_on = {
        "task": env_id,
        "model_and_guide": fingerprint,
        "settings": asdict(settings),
        "version": ESTIMATE_VERSION,
    }
    return hashlib.sha256(json.dumps(depends_on, sort_keys=True).encode()).hexdigest()[:20]


def load_or_estimate(env_id: str, cfg: SupervisorConfig) -> tuple[LevelSetEstimate, dict[str, Any]]:
    """The task's model-based estimate and its report (``cache``: hit or miss)."""
    problem = model_problem(env_id)  # NoModelError for tasks without a model
    settings = settings_of(cfg)
    path = cache_dir() / f"{cache_key(env_id, problem.fingerprint, settings)}.json"
    if path.exists():
        stored = json.loads(path.read_text())
        return LevelSetEstimate.from_json(stored["estimate"]), {
            **stored["report"],
            "cache": "hit",
            "cache_path": str(path),
        }
    estimate, report = estimate_level_set(problem, settings)
    data = {"estimate": estimate.to_json(), "report": asdict(report)}
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_suffix(".tmp")
    tmp.write_text(json.dumps(data, indent=2))
    os.replace(tmp, path)
    return estimate, {**data["report"], "cache": "miss", "cache_path": str(path)}
