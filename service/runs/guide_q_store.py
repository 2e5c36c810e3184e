"""Q^G for a job: fitted once per (task, guide, proficiency, seed, fitting settings), cached.

The cache lives in ``$SHEPHERD_CACHE`` (default ``~/.cache/shepherd``) under a key
hashed from everything the fit depends on; a later run with the same key reuses it.
Each run also keeps its own copy (``guide_q.pt``) and a report (``guide_q.json``, a
``GuideQReport``), so a resume never depends on the cache.
"""

from __future__ import annotations

import hashlib
import json
import os
import time
from dataclasses import asdict, dataclass, fields, replace
from pathlib import Path
from typing import Any, Literal

import numpy as np
import torch

from agent.config import ExplorationConfig, TrainConfig
from agent.guide_q import GuideQ, GuideQQuality, fit_guide_q, guide_q_quality, value_horizon
from agent.progress import GUIDE_ROLLOUTS, MEASURING_QG, ProgressFn, no_progress
from agent.rollout import episode_seeds, run_episode
from controllers.guides import Guide, identity
from controllers.protocols import TaskShape
from controllers.tasks import GymTask, fixed_test_seeds
from service.runs.cache import cache_root

QG_SEED_OFFSET = 7_777_777
"""Q^G's data episodes are seeded apart from any run's training episodes."""


@dataclass(frozen=True)
class GuideQReport:
    """What fitting Q^G cost and how good it is: a run's ``guide_q.json``, and the report
    stored with each cached Q^G (there without ``cache`` and ``cache_path``)."""

    env_steps: int
    """Guide env steps Q^G was fitted on (not counted in the run's env steps)."""
    gather_seconds: float
    fit_seconds: float
    quality_seconds: float | None
    """None in a report stored before the quality measurement was timed."""
    final_loss: float | None
    guide_test_success: float
    v0_horizon: int | None
    """Steps the guide's returns ran for (None: the task's own episodes, which have no
    time limit, or a report stored before the returns ran past the limit)."""
    quality: GuideQQuality
    """Predicted V^G(s0) against the guide's returns: the ``v0_*`` keys of the JSON."""
    cache: Literal["hit", "miss"] | None = None
    cache_path: str | None = None

    def describe(self) -> str:
        """The line ``shepherd train`` prints when a run with Q^G starts."""
        seconds = self.gather_seconds + self.fit_seconds + (self.quality_seconds or 0.0)
        over = f" over {self.v0_horizon} steps" if self.v0_horizon else ""
        q = self.quality
        return (
            f"Q^G ({self.cache}): fitted on {self.env_steps} guide env steps in "
            f"{seconds:.0f} s (not counted in the run's env steps); V^G(s0) error "
            f"{q.mean_error:+.2f}, correlation {q.correlation:.2f} with the "
            f"guide's discounted returns{over}"
        )

    def to_json(self) -> dict[str, Any]:
        out: dict[str, Any] = {
            "env_steps": self.env_steps,
            "gather_seconds": self.gather_seconds,
            "fit_seconds": self.fit_seconds,
        }
        if self.quality_seconds is not None:
            out["quality_seconds"] = self.quality_seconds
        out |= {
            "final_loss": self.final_loss,
            "guide_test_success": self.guide_test_success,
            "v0_horizon": self.v0_horizon,
            **{f"v0_{k}": v for k, v in asdict(self.quality).items()},
        }
        if self.cache is not None:
            out |= {"cache": self.cache, "cache_path": self.cache_path}
        return out

    @classmethod
    def from_json(cls, data: dict[str, Any]) -> GuideQReport:
        quality = GuideQQuality(**{f.name: data[f"v0_{f.name}"] for f in fields(GuideQQuality)})
        return cls(
            env_steps=data["env_steps"],
            gather_seconds=data["gather_seconds"],
            fit_seconds=data["fit_seconds"],
            quality_seconds=data.get("quality_seconds"),
            final_loss=data.get("final_loss"),
            guide_test_success=data["guide_test_success"],
            v0_horizon=data.get("v0_horizon"),
            quality=quality,
            cache=data.get("cache"),
            cache_path=data.get("cache_path"),
        )

    @classmethod
    def read(cls, path: Path) -> GuideQReport:
        return cls.from_json(json.loads(path.read_text()))


def cache_dir() -> Path:
    return cache_root() / "guide_q"


def cache_key(cfg: TrainConfig, guide: Guide) -> str:
    g = cfg.guidance
    depends_on = {
        "task": cfg.task,
        **identity(guide),
        "seed": cfg.seed,
        "collect_steps": g.qg_collect_steps,
        "gradient_steps": g.qg_gradient_steps,
        "noise": [g.qg_noise_std, g.qg_random_eps],
        "td3": cfg.td3.model_dump(mode="json"),
        "replay": cfg.replay.model_dump(mode="json"),
        "version": 1,
    }
    return hashlib.sha256(json.dumps(depends_on, sort_keys=True).encode()).hexdigest()[:20]


def _gather(task: GymTask, guide: Guide, cfg: TrainConfig, on_progress: ProgressFn) -> list:
    g = cfg.guidance
    noise = ExplorationConfig(noise_std=g.qg_noise_std, random_eps=g.qg_random_eps)
    episodes: list = []
    steps = 0
    on_progress(GUIDE_ROLLOUTS, 0, g.qg_collect_steps)
    while steps < g.qg_collect_steps:
        reset_seed, rng = episode_seeds(cfg.seed + QG_SEED_OFFSET, len(episodes))
        e = run_episode(
            task, guide, episode_id=len(episodes), reset_seed=reset_seed, exploration=noise, rng=rng
        )
        episodes.append(e)
        steps += len(e)
        # The last episode may run past the target: the bar stops at its end.
        on_progress(GUIDE_ROLLOUTS, min(steps, g.qg_collect_steps), g.qg_collect_steps)
    return episodes


def _quality(
    task: GymTask,
    shape: TaskShape,
    guide: Guide,
    qg: GuideQ,
    cfg: TrainConfig,
    on_progress: ProgressFn = no_progress,
) -> dict[str, Any]:
    """The guide's test success, and V^G(s0) against its return over the horizon Q^G
    predicts: the report's ``guide_test_success``, ``v0_horizon`` and ``quality``.

    The success rate is over the task's own time limit, as every other test figure. The
    returns come from the same test pairs run past that limit (``value_horizon``): the TD
    targets bootstrap through the limit, and a return cut there reads as a bias of up to
    -18 per unsolved pair (gamma 0.98, Fetch's 50 steps) that Q^G does not have.
    """
    seeds = fixed_test_seeds(cfg.schedule.test_set_size)
    limit = task.env.spec.max_episode_steps if task.env.spec is not None else None
    bound = max(map(abs, shape.reward_range)) if shape.reward_range else 1.0
    horizon = value_horizon(cfg.td3.gamma, bound or 1.0)
    runs_past_limit = limit is not None and limit < horizon
    episodes = len(seeds) * (2 if runs_past_limit else 1)
    on_progress(MEASURING_QG, 0, episodes)

    def measured(on: GymTask, offset: int) -> list:
        out = []
        for i, s in enumerate(seeds):
            out.append(run_episode(on, guide, episode_id=-1 - i, reset_seed=s))
            on_progress(MEASURING_QG, offset + i + 1, episodes)
        return out

    test = measured(task, 0)
    long = test  # no time limit, or one past the horizon: the test episodes are long enough
    if runs_past_limit:
        long_task = GymTask(cfg.task, max_episode_steps=horizon)
        long = measured(long_task, len(seeds))
        long_task.env.close()
    quality = guide_q_quality(qg, guide, long, cfg.td3.gamma)
    return {
        "guide_test_success": float(np.mean([e.success for e in test])),
        "v0_horizon": horizon if long is not test else limit,
        "quality": quality,
    }


def _store(path: Path, qg: GuideQ, report: GuideQReport) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_suffix(f".{os.getpid()}.tmp")
    torch.save({"guide_q": qg.state_dict(), "report": report.to_json()}, tmp)
    os.replace(tmp, path)


def load_or_fit(
    cfg: TrainConfig,
    task: GymTask,
    shape: TaskShape,
    guide: Guide,
    on_progress: ProgressFn = no_progress,
) -> tuple[GuideQ, GuideQReport]:
    """Q^G for this job and a report of what it cost and how good it is (a run keeps it
    as ``guide_q.json``). ``on_progress`` hears of each phase of a fit: the guide's
    rollouts, the gradient steps, the quality measurement."""
    path = cache_dir() / f"{cache_key(cfg, guide)}.pt"
    if path.exists():
        stored = torch.load(path, weights_only=False)
        qg = GuideQ.from_state_dict(stored["guide_q"], cfg, shape)
        report = GuideQReport.from_json(stored["report"])
        if "v0_horizon" not in stored["report"]:  # stored before the returns ran past the limit
            report = replace(report, **_quality(task, shape, guide, qg, cfg, on_progress))
            _store(path, qg, report)
        return qg, replace(report, cache="hit", cache_path=str(path))
    started = time.perf_counter()
    episodes = _gather(task, guide, cfg, on_progress)
    gathered = time.perf_counter()
    g = cfg.guidance
    qg, losses = fit_guide_q(
        cfg, shape, guide, episodes, g.qg_gradient_steps, cfg.seed, on_progress
    )
    fitted = time.perf_counter()
    quality = _quality(task, shape, guide, qg, cfg, on_progress)
    report = GuideQReport(
        env_steps=int(sum(len(e) for e in episodes)),
        gather_seconds=round(gathered - started, 1),
        fit_seconds=round(fitted - gathered, 1),
        quality_seconds=round(time.perf_counter() - fitted, 1),
        final_loss=float(np.mean(losses[-10:])) if losses else None,
        **quality,
    )
    _store(path, qg, report)
    return qg, replace(report, cache="miss", cache_path=str(path))
