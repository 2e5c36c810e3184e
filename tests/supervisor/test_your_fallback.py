"""Your controller is the fallback: on a task and a controller written apart from Shepherd
(here, in this file), the supervisor hands control to that controller, locally, on
simulator workers and as a REST job.

The task: a point in the plane must reach a goal on the far side of a disc it must not
enter; the env says so in ``info["unsafe"]`` and registers nothing with Shepherd beyond
``gym.register``. The controller goes round the disc. The learner, unguided
(``--method none``), heads straight for the goal through the disc; supervised, the
controller takes over before it enters. Simulator workers import this module by its path
(``tests.supervisor.test_your_fallback``), as they import a user's task module.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import gymnasium as gym
import numpy as np
import pytest

from agent.config import TrainConfig
from agent.run_dir import RunDirectory
from controllers.guides import Guide, GuideError, import_path, resolve_guide
from service.runs.compose import start_run
from service.runs.run_guides import RunGuides, run_guides
from service.transport.collector import WorkerOptions
from tests.conftest import tiny_config
from tests.controllers.reach_target import ReachTarget

MODULE = __name__
ENV_ID = "PlaneAroundDisc-v0"
TASK = f"{MODULE}:{ENV_ID}"
GUIDE = f"{MODULE}:go_round"
STEP = 0.1
"""How far one step of action 1 moves the point."""
RADIUS = 0.35
"""The unsafe disc, centred on the origin."""
HORIZON = 40


class PlaneAroundDisc(ReachTarget):
    """From the left of the disc to a goal on its right (the point, its spaces and its
    reward are ``ReachTarget``'s: 0 within ``TOLERANCE`` of the goal, else -1);
    ``info["unsafe"]`` inside the disc."""

    def reset(self, *, seed: int | None = None, options: Any = None) -> tuple[dict, dict]:
        gym.Env.reset(self, seed=seed)
        self.x = np.array([-0.8, self.np_random.uniform(-0.25, 0.25)], np.float32)
        self.goal = np.array([0.8, self.np_random.uniform(-0.25, 0.25)], np.float32)
        return self._obs(), {}

    def step(self, action: np.ndarray) -> tuple[dict, float, bool, bool, dict]:
        move = STEP * np.clip(np.asarray(action, np.float32), -1.0, 1.0)
        self.x = np.clip(self.x + move, -2.0, 2.0).astype(np.float32)
        obs = self._obs()
        reward = float(self.compute_reward(obs["achieved_goal"], obs["desired_goal"], None))
        unsafe = bool(np.linalg.norm(self.x) < RADIUS)
        return obs, reward, False, False, {"is_success": float(reward == 0.0), "unsafe": unsafe}


if ENV_ID not in gym.registry:
    gym.register(ENV_ID, entry_point=f"{MODULE}:PlaneAroundDisc", max_episode_steps=HORIZON)


def _distance_to_segment(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Each row's distance from the origin to the segment from ``a`` to ``b``."""
    d = b - a
    t = np.clip(-(a * d).sum(-1) / np.maximum((d * d).sum(-1), 1e-9), 0.0, 1.0)
    return np.linalg.norm(a + t[:, None] * d, axis=-1)


def go_round(obs: np.ndarray, goal: np.ndarray) -> np.ndarray:
    """Straight to the goal where the way is clear of the disc; else round it, on the side
    the point is on: up (or down) to a corner left of the disc, across to one right of it,
    and on to the goal."""
    x = obs[:, :2]
    clear = _distance_to_segment(x, goal) > RADIUS + 0.05
    side = np.where(x[:, 1] >= 0.0, 1.0, -1.0)
    rising = (x[:, 0] < -0.44) & (np.abs(x[:, 1]) < 0.49)
    corner_x = np.where(rising, -0.45, 0.45)
    corner = np.stack([corner_x, side * 0.5], axis=-1)
    target = np.where(clear[:, None], goal, corner)
    return np.clip((target - x) / STEP, -1.0, 1.0).astype(np.float32)


def straight(obs: np.ndarray, goal: np.ndarray) -> np.ndarray:
    """Straight to the goal, through the disc: a controller the supervisor must not trust."""
    return np.clip((goal - obs[:, :2]) / STEP, -1.0, 1.0).astype(np.float32)


STEPS = 3000


def config(supervised: bool, **overrides: Any) -> TrainConfig:
    """``shepherd train --task TASK --guide GUIDE --method none --supervisor on|off``, with
    small networks and a risk critic fitted on short rollouts."""
    return tiny_config(
        task=TASK,
        method="none",
        steps=STEPS,
        **{
            "guidance.guide": GUIDE,
            "supervisor.enabled": supervised,
            "schedule.train_every": 200,
            "schedule.gradient_steps": 200,
            "schedule.learning_starts": 200,
            "schedule.eval_every": STEPS,
            "schedule.checkpoint_every": STEPS,
            "schedule.test_set_size": 10,
            **(
                {"supervisor.estimator": "risk", "supervisor.risk_collect_steps": 4000}
                if supervised
                else {}
            ),
            **overrides,
        },
    )


def violations(run: Path) -> int:
    """Training episodes that entered the disc, from the run's last training row."""
    rows = [json.loads(line) for line in (run / "metrics.jsonl").read_text().splitlines()]
    return int([r for r in rows if r["kind"] == "train"][-1]["safety_violations_total"])


def train(run: Path, cfg: TrainConfig, workers: WorkerOptions | None = None) -> int:
    trainer, _ = start_run(run, cfg, workers=workers)
    try:
        trainer.train()
    finally:
        trainer.close()
    return violations(run)


@pytest.fixture(scope="module")
def cache(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """One cache for the module's runs: the risk critic is fitted once, then reused."""
    return tmp_path_factory.mktemp("cache")


@pytest.fixture(scope="module")
def unsupervised(tmp_path_factory: pytest.TempPathFactory, cache: Path) -> int:
    """The unguided learner's training violations, unsupervised."""
    with pytest.MonkeyPatch.context() as mp:
        mp.setenv("SHEPHERD_CACHE", str(cache))
        return train(tmp_path_factory.mktemp("off") / "run", config(False))


def test_the_guide_the_run_names_is_the_one_that_takes_over() -> None:
    guides = run_guides(config(True))
    assert guides.imitated is None  # method none imitates nothing
    assert guides.fallback is not None and guides.fallback.path == GUIDE
    other = run_guides(config(True, **{"supervisor.guide": f"{MODULE}:straight"}))
    assert other.fallback is not None and other.fallback.path == f"{MODULE}:straight"


def test_supervised_on_your_task_with_your_controller_violates_a_tenth_as_often(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch, unsupervised: int, cache: Path
) -> None:
    monkeypatch.setenv("SHEPHERD_CACHE", str(cache))
    supervised = train(tmp_path / "on", config(True))
    assert unsupervised >= 10, unsupervised  # the learner does head through the disc
    assert supervised <= 0.1 * unsupervised, (supervised, unsupervised)
    print(f"training violations: {supervised} supervised, {unsupervised} unsupervised")
    stored = RunDirectory.open(tmp_path / "on").load_config()
    assert stored.fallback_guide == GUIDE  # a resume rebuilds the same fallback


def test_on_two_zenoh_workers_your_controller_takes_over_there(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch, unsupervised: int, cache: Path
) -> None:
    monkeypatch.setenv("SHEPHERD_CACHE", str(cache))
    workers = WorkerOptions(local=2)
    supervised = train(tmp_path / "on", config(True), workers)
    assert supervised <= 0.1 * unsupervised, (supervised, unsupervised)
    print(f"on 2 workers: {supervised} supervised, {unsupervised} unsupervised")


def test_a_guide_no_import_can_find_is_refused_for_workers_in_one_line(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    monkeypatch.setenv("SHEPHERD_CACHE", str(tmp_path / "cache"))
    lambda_guide = Guide("my lambda", lambda obs, goal: go_round(obs, goal))
    with pytest.raises(GuideError) as refused:
        import_path(lambda_guide, TASK)
    message = str(refused.value)
    assert "\n" not in message and "package.module:name" in message and "lambda" in message
    assert import_path(resolve_guide(TASK, GUIDE), TASK) == GUIDE
    cfg = config(True)
    given = RunGuides(imitated=None, fallback=lambda_guide)
    with pytest.raises(GuideError, match="cannot be sent to simulator workers"):
        start_run(tmp_path / "run", cfg, workers=WorkerOptions(local=2), guides=given)
    assert not (tmp_path / "run").exists()


USER_FETCH_GUIDE = "tests.controllers.example_user_guide:straight_to_goal"


class OutOfTheWorkspace:
    """A learner gone wrong: the gripper sideways, out of its workspace."""

    def act(self, obs: np.ndarray, goal: np.ndarray) -> np.ndarray:
        return np.tile(np.array([[0.0, 1.0, 0.0, 0.0]], np.float32), (len(obs), 1))


def test_on_a_fetch_task_the_users_guide_takes_over_not_the_built_in() -> None:
    from agent.progress import no_progress
    from agent.rollout import run_episode
    from controllers.tasks import GymTask
    from service.runs.compose import supervisor_for

    cfg = tiny_config(
        method="none",
        **{
            "guidance.guide": USER_FETCH_GUIDE,
            "supervisor.enabled": True,
            "supervisor.estimator": "simulator",
            "supervisor.simulator_horizon": 5,
        },
    )
    task = GymTask(cfg.task)
    parts = supervisor_for(None, cfg, task, task.info().shape, no_progress)
    fallback = parts.supervisor.guide
    assert isinstance(fallback, Guide) and fallback.path == USER_FETCH_GUIDE
    episode = run_episode(
        task, OutOfTheWorkspace(), episode_id=0, reset_seed=3, supervisor=parts.supervisor
    )
    acted = episode.guide_acted
    assert acted.sum() >= 3, acted.sum()  # the supervisor did take over
    obs, goal = episode.obs[:-1][acted], episode.desired_goal[acted]
    user = resolve_guide(cfg.task, USER_FETCH_GUIDE).act(obs, goal)
    builtin = resolve_guide(cfg.task).act(obs, goal)
    np.testing.assert_allclose(episode.actions[acted], user, atol=1e-6)
    assert not np.allclose(episode.actions[acted], builtin, atol=1e-3)


def test_as_a_rest_job_your_controller_takes_over_and_the_job_says_so(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch, unsupervised: int, cache: Path
) -> None:
    from tests.service.live import ThreadServer, wait_for

    monkeypatch.setenv("SHEPHERD_CACHE", str(cache))
    spec = config(True).model_dump(mode="json")
    allowed = {"task_modules": ("tests.supervisor",), "guide_modules": ("tests.supervisor",)}
    with ThreadServer(tmp_path / "data", poll_seconds=0.2, **allowed) as server:
        http = server.client()
        # The fallback passes the same allow-list as an imitated guide.
        other = {**spec, "supervisor": {**spec["supervisor"], "guide": "elsewhere:controller"}}
        refused = http.post("/jobs", json=other)
        assert refused.status_code == 422, refused.text
        assert refused.json()["detail"].startswith("supervisor.guide: 'elsewhere:controller'")
        job = http.post("/jobs", json=spec).json()
        assert job["guides"] == {"imitated": None, "fallback": GUIDE}

        def ended() -> dict | None:
            now = http.get(f"/jobs/{job['id']}").json()
            return now if now["status"] in ("succeeded", "failed") else None

        done = wait_for("the supervised job", ended, timeout_s=600)
        assert done["status"] == "succeeded", done["reason"]
        supervised = violations(server.settings.data_dir / "runs" / job["id"])
    assert supervised <= 0.1 * unsupervised, (supervised, unsupervised)
    print(f"as a job: {supervised} supervised, {unsupervised} unsupervised")


def test_a_risk_fit_whose_rollouts_find_too_few_unsafe_says_what_to_raise(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    from supervisor.lyapunov import EstimateError

    monkeypatch.setenv("SHEPHERD_CACHE", str(tmp_path / "cache"))
    # Perturbations of one step, barely noisy: the controller recovers from every one.
    gentle = config(
        True,
        **{"supervisor.risk_perturb_steps": 1, "supervisor.risk_noise_std": 0.01},
    )
    with pytest.raises(EstimateError) as refused:
        start_run(tmp_path / "run", gentle)
    message = str(refused.value)
    assert "\n" not in message and "too few to rank actions by" in message
    assert "supervisor.risk_collect_steps" in message and "risk_perturb_steps (1)" in message
    assert "supervisor.risk_min_unsafe: 10" in message
    assert not (tmp_path / "run").exists()
