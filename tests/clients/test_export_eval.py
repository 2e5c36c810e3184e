"""A trained policy taken away: ``shepherd export`` round trip, ``shepherd eval`` on the test
set with and without the run's supervisor, and ``--video`` as an animated GIF. Real runs
of real MuJoCo tasks through the command line."""

from __future__ import annotations

import importlib.util
import json
import subprocess
import sys
from pathlib import Path
from typing import Any

import numpy as np
import pytest
import torch
from PIL import Image

from agent.export import FORMAT, load_policy
from agent.learner import Learner
from agent.onnx_policy import OnnxPolicy
from agent.run_dir import RunDirectory
from clients.cli import eval as policy_eval  # not its test_set_episodes: pytest would collect it
from clients.cli import main
from clients.cli.export import load_source
from controllers.offscreen import BACKENDS, probe_backend
from controllers.tasks import GymTask, fixed_test_seeds
from tests.conftest import tiny_config
from tests.service.live import child_env

TINY = [
    "--steps",
    "400",
    "--eval-every",
    "200",
    "--no-progress",
    "--set",
    "td3.hidden=[32,32]",
    "--set",
    "schedule.train_every=100",
    "--set",
    "schedule.gradient_steps=20",
    "--set",
    "schedule.learning_starts=100",
    "--set",
    "schedule.test_set_size=3",
    "--set",
    "replay.capacity=5000",
]


@pytest.fixture(scope="module")
def run(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A short real FetchReach run, trained through the command line."""
    run_dir = tmp_path_factory.mktemp("export") / "run"
    assert main(["train", "--task", "FetchReach-v4", "--run-dir", str(run_dir), *TINY]) == 0
    return run_dir


def _plain(value: Any) -> bool:
    """Only what ``weights_only`` loading allows, and nothing that names code."""
    if isinstance(value, dict):
        return all(isinstance(k, str) and _plain(v) for k, v in value.items())
    if isinstance(value, list):
        return all(_plain(v) for v in value)
    return isinstance(value, torch.Tensor | int | float | str)


def _observations(task: GymTask, count: int) -> tuple[np.ndarray, np.ndarray]:
    """Observations and goals of the test pairs' first states, and points around them."""
    firsts = [task.reset(seed) for seed in fixed_test_seeds(count)]
    obs = np.stack([o for o, _, _ in firsts])
    goal = np.stack([g for _, _, g in firsts])
    rng = np.random.default_rng(0)
    obs = np.concatenate([obs, obs + rng.normal(0, 0.05, obs.shape)]).astype(np.float32)
    goal = np.concatenate([goal, goal + rng.normal(0, 0.05, goal.shape)]).astype(np.float32)
    return obs, goal


def test_exported_policy_acts_as_the_runs_actor(run: Path, tmp_path: Path, capsys) -> None:
    out = tmp_path / "policy.pt"
    assert main(["export", str(run), "-o", str(out)]) == 0
    assert "hidden [32, 32]" in capsys.readouterr().out
    document = torch.load(out, weights_only=True)
    assert document["format"] == FORMAT and _plain(document)
    assert document["task"] == "FetchReach-v4" and document["hidden"] == [32, 32]
    assert document["trained"]["env_steps"] == 400

    policy = load_policy(out)
    stored = RunDirectory.open(run)
    cfg = stored.load_config()
    task = GymTask(cfg.task)
    learner = Learner(cfg, task.info().shape)  # the run's own actor, from its checkpoint
    checkpoint = stored.load_checkpoint()
    assert checkpoint is not None
    learner.load_state_dict(checkpoint["learner"])
    obs, goal = _observations(task, 20)
    actions = policy.act(obs, goal)
    # What the run's evaluation and workers run: the same arithmetic, bit for bit.
    assert np.array_equal(actions, learner.snapshot().act(obs, goal))
    x = np.concatenate([learner.obs_norm.normalize(obs), learner.goal_norm.normalize(goal)], -1)
    with torch.no_grad():
        torch_actions = learner.td3.actor(torch.from_numpy(x)).numpy()
    np.testing.assert_allclose(actions, torch_actions, atol=1e-5)
    assert actions.shape == (40, 4) and np.ptp(actions, axis=0).min() > 1e-3  # not constant
    np.testing.assert_allclose(policy.act(obs[0], goal[0]), actions[0], atol=1e-6)  # one alone
    assert np.array_equal(policy.act(obs, goal), actions)  # deterministic: no noise
    scaled = policy.env_action(obs, goal)
    assert np.all(scaled >= policy.action_low) and np.all(scaled <= policy.action_high)


def test_eval_scores_as_the_runs_own_evaluation(run: Path, tmp_path: Path, capsys) -> None:
    last = [r for r in RunDirectory.open(run).read_metrics() if r["kind"] == "eval"][-1]
    assert main(["eval", str(run), "--json"]) == 0
    report = json.loads(capsys.readouterr().out)
    # The same three test pairs as the run's last evaluation, by the same code.
    assert report["episodes"] == 3 and report["supervisor"] is False
    assert report["success_rate"] == last["success_rate"]
    assert report["mean_return"] == pytest.approx(last["mean_return"])
    names = {"gripper outside its workspace"}  # FetchReach: no table predicate (no object)
    assert set(report["unsafe_by"]) == names
    assert report["unsafe_episodes"] == last["safety_violations"]

    policy = tmp_path / "policy.pt"
    assert main(["export", str(run), "-o", str(policy)]) == 0
    capsys.readouterr()
    assert main(["eval", str(policy), "--task", "FetchReach-v4", "--episodes", "3"]) == 0
    printed = capsys.readouterr().out
    assert f"success rate {last['success_rate']:.2f} on 3 test pairs" in printed
    per = ", ".join(f"{name} {n}" for name, n in report["unsafe_by"].items())
    assert (
        "supervisor off" in printed
        and f"unsafe in {last['safety_violations']} of 3 ({per})" in printed
    )


@pytest.fixture(scope="module")
def onnx_file(run: Path, tmp_path_factory: pytest.TempPathFactory) -> Path:
    """The run's actor exported as ONNX through the command line."""
    out = tmp_path_factory.mktemp("onnx") / "policy.onnx"
    assert main(["export", str(run), "--format", "onnx", "-o", str(out)]) == 0
    return out


def test_onnx_export_acts_as_the_run_on_its_test_pairs(run: Path, onnx_file: Path) -> None:
    loaded = load_source(str(run))
    onnx = load_source(str(onnx_file), "FetchReach-v4")
    assert isinstance(onnx.policy, OnnxPolicy) and onnx.policy.trained == loaded.policy.trained
    task = GymTask("FetchReach-v4")
    # The run's own policy on the first 10 pairs of the fixed test set, and the ONNX file
    # under onnxruntime fed every state those episodes visited.
    episodes = policy_eval.test_set_episodes(loaded, task, None, 10)
    obs = np.concatenate([e.obs[:-1] for e in episodes])
    goal = np.concatenate([e.desired_goal for e in episodes])
    actions = np.concatenate([e.actions for e in episodes])
    assert obs.shape == (500, 10) and np.ptp(actions, axis=0).min() > 1e-3  # not constant
    difference = np.abs(onnx.policy.act(obs, goal) - actions).max()
    assert difference < 1e-5, difference
    # Run as eval runs it, the ONNX file goes through the same test episodes.
    again = policy_eval.test_set_episodes(onnx, task, None, 10)
    for mine, theirs in zip(again, episodes, strict=True):
        np.testing.assert_allclose(mine.actions, theirs.actions, atol=1e-5, rtol=0)
        np.testing.assert_allclose(mine.obs, theirs.obs, atol=1e-4, rtol=0)
        assert (mine.success, mine.total_reward) == (theirs.success, theirs.total_reward)


def test_eval_of_the_onnx_file_scores_the_runs_last_evaluation(
    run: Path, onnx_file: Path, capsys
) -> None:
    capsys.readouterr()
    last = [r for r in RunDirectory.open(run).read_metrics() if r["kind"] == "eval"][-1]
    assert last["episodes"] == 3  # the run's (unsupervised) evaluation: its 3 test pairs
    argv = ["eval", str(onnx_file), "--task", "FetchReach-v4", "--episodes", "3", "--json"]
    assert main(argv) == 0
    report = json.loads(capsys.readouterr().out)
    assert report["source"].startswith("ONNX policy file") and report["supervisor"] is False
    assert report["episodes"] == 3 and report["success_rate"] == last["success_rate"]
    assert report["mean_return"] == pytest.approx(last["mean_return"])
    assert report["unsafe_episodes"] == last["safety_violations"]
    unsafe_by = {k.removeprefix("safety_violations/"): v for k, v in last.items() if "/" in k}
    assert {k.replace(" ", "_"): v for k, v in report["unsafe_by"].items()} == unsafe_by


@pytest.mark.parametrize(
    ("argv", "missing", "message"),
    [
        (
            ["export", "RUN", "--format", "onnx", "-o", "OUT"],
            "onnxscript",
            "--format onnx needs the export extra (onnxscript missing): pip install 'shepherd[export]'",
        ),
        (
            ["eval", "ONNX"],
            "onnxruntime",
            "running an ONNX policy needs onnxruntime: pip install 'shepherd[export]'",
        ),
    ],
)
def test_a_missing_export_extra_is_one_line(
    run: Path, onnx_file: Path, tmp_path: Path, capsys, monkeypatch, argv, missing, message
) -> None:
    find_spec = importlib.util.find_spec
    monkeypatch.setattr(
        importlib.util,
        "find_spec",
        lambda name, *a: None if name == missing else find_spec(name, *a),
    )
    places = {"RUN": run, "ONNX": onnx_file, "OUT": tmp_path / "policy.onnx"}
    assert main([str(places.get(a, a)) for a in argv]) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and err.startswith("shepherd: error:") and message in err
    assert not (tmp_path / "policy.onnx").exists()


@pytest.mark.parametrize(
    ("argv", "message"),
    [
        (["export", "RUN_NO_CHECKPOINT"], "has no checkpoint yet"),
        (
            ["export", "RUN", "--format", "onnx", "-o", "policy.pt"],
            "an ONNX policy file's name must end in .onnx",
        ),
        (["export", "RUN", "-o", "policy.onnx", "--format", "pt"], "only ONNX files end in .onnx"),
        (["eval", "NOT_AN_ONNX_POLICY"], "cannot read ONNX policy"),
        (["export", "/nonexistent/run"], "does not exist"),
        (["eval", "NOT_A_POLICY"], "is not a policy file"),
        (["eval", "RUN", "--supervisor", "on"], "trained without the supervisor"),
        (["eval", "RUN", "--task", "FetchPush-v4"], "the policy was trained on FetchReach-v4"),
        (["eval", "RUN", "--episodes", "0"], "--episodes must be at least 1"),
    ],
)
def test_bad_input_is_one_line(
    run: Path, tmp_path: Path, capsys, argv: list[str], message: str
) -> None:
    bare = tmp_path / "bare"
    RunDirectory.create(bare, tiny_config())
    (tmp_path / "notes.txt").write_text("not a policy")
    (tmp_path / "notes.onnx").write_text("not a model")
    places = {
        "RUN": run,
        "RUN_NO_CHECKPOINT": bare,
        "NOT_A_POLICY": tmp_path / "notes.txt",
        "NOT_AN_ONNX_POLICY": tmp_path / "notes.onnx",
    }
    before = sorted(p.name for p in run.iterdir())
    assert main([str(places.get(a, a)) for a in argv]) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and err.startswith("shepherd: error:") and message in err
    assert sorted(p.name for p in run.iterdir()) == before


def rendering_unavailable() -> str | None:
    """Why no offscreen backend draws here; None when one does."""
    reasons = [f"{b}: {probe_backend(b)}" for b in BACKENDS]
    if any(r.endswith(": None") for r in reasons):
        return None
    return "no offscreen OpenGL (.ci/run installs libegl1 libegl-mesa0 libgl1-mesa-dri): " + (
        "; ".join(reasons)
    )


def test_video_is_an_animated_gif_of_a_test_episode(run: Path, tmp_path: Path) -> None:
    why = rendering_unavailable()
    if why is not None:
        pytest.skip(why)
    gif = tmp_path / "episode.gif"
    # In a process of its own, as users and the service run it: MuJoCo binds a process
    # to one GL platform.
    done = subprocess.run(
        [sys.executable, "-m", "clients.cli", "eval", str(run), "--video", str(gif)],
        env=child_env(),
        capture_output=True,
        text=True,
        timeout=300,
    )
    assert done.returncode == 0, done.stderr
    assert "success rate" in done.stdout and f"wrote {gif}: test pair 0, 51 frames" in done.stdout
    with Image.open(gif) as image:
        assert image.format == "GIF" and image.is_animated and image.n_frames == 51
        assert image.size == (256, 256) and image.info["loop"] == 0
        first = np.asarray(image.convert("RGB"))
        image.seek(image.n_frames - 1)
        last = np.asarray(image.convert("RGB"))
    assert first.std() > 10  # a scene, not a blank picture
    assert not np.array_equal(first, last)  # the arm moved
