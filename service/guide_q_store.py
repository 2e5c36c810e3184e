"""Q^G for a job: fitted once per (task, guide, proficiency, seed, fitting settings), cached.

The cache lives in ``$SHEPHERD_CACHE`` (default ``~/.cache/shepherd``) under a key
hashed from everything the fit depends on; a later run with the same key reuses it.
Each run also keeps its own copy (``guide_q.pt``) and a report (``guide_q.json``), so a
resume never depends on the cache.
"""

from __future__ import annotations

import hashlib
import json
import os
import time
from dataclasses import asdict
from pathlib import Path
from typing import Any

import numpy as np
import torch

from agent.config import ExplorationConfig, TrainConfig
from agent.guide_q import GuideQ, fit_guide_q, guide_q_quality, value_horizon
from agent.rollout import episode_seeds, run_episode
from controllers.guides import Guide
from controllers.protocols import TaskShape
from controllers.tasks import GymTask, fixed_test_seeds

QG_SEED_OFFSET = 7_777_777
"""Q^G's data episodes are seeded apart from any run's training episodes."""


def cache_dir() -> Path:
    return Path(os.environ.get("SHEPHERD_CACHE", Path.home() / ".cache" / "shepherd")) / "guide_q"


def cache_key(cfg: TrainConfig, guide: Guide) -> str:
    g = cfg.guidance
    depends_on = {
        "task": cfg.task,
        "guide": guide.name,
        "proficiency": asdict(guide.proficiency),
        "seed": cfg.seed,
        "collect_steps": g.qg_collect_steps,
        "gradient_steps": g.qg_gradient_steps,
        "noise": [g.qg_noise_std, g.qg_random_eps],
        "td3": cfg.td3.model_dump(mode="json"),
        "replay": cfg.replay.model_dump(mode="json"),
        "version": 1,
    }
    return hashlib.sha256(json.dumps(depends_on, sort_keys=True).encode()).hexdigest()[:20]


def _gather(task: GymTask, guide: Guide, cfg: TrainConfig) -> list:
    g = cfg.guidance
    noise = ExplorationConfig(noise_std=g.qg_noise_std, random_eps=g.qg_random_eps)
    episodes: list = []
    steps = 0
    while steps < g.qg_collect_steps:
        reset_seed, rng = episode_seeds(cfg.seed + QG_SEED_OFFSET, len(episodes))
        e = run_episode(task, guide, episode_id=len(episodes), reset_seed=reset_seed,
                        exploration=noise, rng=rng)  # fmt: skip
        episodes.append(e)
        steps += len(e)
    return episodes


def _quality(task: GymTask, shape: TaskShape, guide: Guide, qg: GuideQ, cfg: TrainConfig) -> dict:
    """The guide's test success, and V^G(s0) against its return over the horizon Q^G predicts.

    The success rate is over the task's own time limit, as every other test figure. The
    returns come from the same test pairs run past that limit (``value_horizon``): the TD
    targets bootstrap through the limit, and a return cut there reads as a bias of up to
    -18 per unsolved pair (gamma 0.98, Fetch's 50 steps) that Q^G does not have.
    """
    seeds = fixed_test_seeds(cfg.schedule.test_set_size)
    test = [run_episode(task, guide, episode_id=-1 - i, reset_seed=s) for i, s in enumerate(seeds)]
    limit = task.env.spec.max_episode_steps if task.env.spec is not None else None
    bound = max(map(abs, shape.reward_range)) if shape.reward_range else 1.0
    horizon = value_horizon(cfg.td3.gamma, bound or 1.0)
    long = test  # no time limit, or one past the horizon: the test episodes are long enough
    if limit is not None and limit < horizon:
        long_task = GymTask(cfg.task, max_episode_steps=horizon)
        long = [run_episode(long_task, guide, episode_id=-1 - i, reset_seed=s)
                for i, s in enumerate(seeds)]  # fmt: skip
        long_task.env.close()
    quality = guide_q_quality(qg, guide, long, cfg.td3.gamma)
    return {
        "guide_test_success": float(np.mean([e.success for e in test])),
        "v0_horizon": horizon if long is not test else limit,
        **{f"v0_{k}": v for k, v in asdict(quality).items()},
    }


def _store(path: Path, qg: GuideQ, report: dict[str, Any]) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_suffix(f".{os.getpid()}.tmp")
    torch.save({"guide_q": qg.state_dict(), "report": report}, tmp)
    os.replace(tmp, path)


def load_or_fit(
    cfg: TrainConfig, task: GymTask, shape: TaskShape, guide: Guide
) -> tuple[GuideQ, dict[str, Any]]:
    """Q^G for this job and a report of what it cost and how good it is."""
    path = cache_dir() / f"{cache_key(cfg, guide)}.pt"
    if path.exists():
        stored = torch.load(path, weights_only=False)
        qg = GuideQ.from_state_dict(stored["guide_q"], cfg, shape)
        report = stored["report"]
        if "v0_horizon" not in report:  # stored before the returns ran past the time limit
            report = {**report, **_quality(task, shape, guide, qg, cfg)}
            _store(path, qg, report)
        return qg, {**report, "cache": "hit", "cache_path": str(path)}
    started = time.perf_counter()
    episodes = _gather(task, guide, cfg)
    gathered = time.perf_counter()
    qg, losses = fit_guide_q(cfg, shape, guide, episodes, cfg.guidance.qg_gradient_steps, cfg.seed)
    fitted = time.perf_counter()
    quality = _quality(task, shape, guide, qg, cfg)
    report = {
        "env_steps": int(sum(len(e) for e in episodes)),
        "gather_seconds": round(gathered - started, 1),
        "fit_seconds": round(fitted - gathered, 1),
        "quality_seconds": round(time.perf_counter() - fitted, 1),
        "final_loss": float(np.mean(losses[-10:])) if losses else None,
        **quality,
    }
    _store(path, qg, report)
    return qg, {**report, "cache": "miss", "cache_path": str(path)}
