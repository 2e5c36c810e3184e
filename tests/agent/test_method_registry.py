"""The guidance-method registry: what the built-in methods answer, and a toy method registered from
this file alone that configs accept, a learner and a real run train with, and the
experiment grid and its figures list."""

import json
from pathlib import Path

import numpy as np
import pytest
import torch

from agent.config import ConfigError, TrainConfig
from agent.episode import Episode
from agent.guidance import (
    Ablation,
    GuidanceMethod,
    method_names,
    method_of,
    register_method,
    unregister_method,
)
from agent.learner import Learner
from agent.td3 import BCInputs
from clients.figures import main_variants
from controllers.guides import resolve_guide
from controllers.tasks import GymTask
from service.runs.compose import start_run
from service.runs.experiment import Cell, GridSpec, ablation_of, build_cells, variants
from tests.conftest import tiny_config

HUGE = 1e9
"""Beyond any return a sparse task can produce, so the toy's indicator is its own choice."""


def first_half_reference(inputs: BCInputs) -> torch.Tensor:
    """Imitate the first half of every batch and never the second, whatever the critics say."""
    reference = torch.full((len(inputs.x),), -HUGE)
    reference[: len(inputs.x) // 2] = HUGE
    return reference


HALF = GuidanceMethod(
    "toy-half",
    "imitates the first half of every batch",
    "tab:brown",
    reference=first_half_reference,
    ablations=(Ablation("toy-half-nobc", {"guidance.bc_term": False}, "tab:olive"),),
)


@pytest.fixture
def toy():
    register_method(HALF)
    yield HALF
    unregister_method(HALF.name)


def test_the_built_in_methods_answer_as_the_paper_sets_them():
    assert method_names() == ("none", "linear", "naive", "qfilter", "qfilter-min")
    assert not method_of("none").needs_guide
    needs_q = [method_of(m).needs_guide_q for m in method_names()]
    assert needs_q == [False, False, False, True, True]
    g = tiny_config().guidance
    assert method_of("none").bc_weight(g, 0) == 0.0
    assert method_of("naive").bc_weight(g, 10**9) == 2.0
    assert method_of("linear").bc_weight(g, 250_000) == pytest.approx(1.0)
    assert method_of("linear").bc_weight(g, 500_000) == 0.0
    assert method_of("qfilter").bc_weight(g.model_copy(update={"bc_term": False}), 0) == 0.0
    # Q^G is needed for qfilter's reference, or to start the critics from it.
    grid = cells("none,linear,naive,qfilter,qfilter-nobc,naive-qginit")
    assert {v: c.cfg.uses_guide_q for v, c in grid.items()} == {
        "none": False,
        "linear": False,
        "naive": False,
        "qfilter": True,
        "qfilter-nobc": True,
        "naive-qginit": True,
    }


def test_an_unknown_method_is_refused_naming_the_field_and_the_known_ones():
    with pytest.raises(ConfigError, match="method: .*'qfilter' or 'qfilter-min'.*not 'toy-half'"):
        TrainConfig.build({"method": "toy-half"})
    with pytest.raises(ValueError, match="already registered: qfilter"):
        register_method(GuidanceMethod("qfilter", "again", "k"))


def test_a_registered_toy_method_is_one_the_config_and_the_grid_know(toy):
    assert TrainConfig.build({"method": "toy-half"}).method == "toy-half"
    schema = TrainConfig.model_json_schema()["properties"]["method"]
    assert schema["enum"] == ["none", "linear", "naive", "qfilter", "qfilter-min", "toy-half"]
    assert "'toy-half': imitates the first half" in schema["description"]
    grid = cells("toy-half,toy-half-nobc,naive")
    assert grid["toy-half-nobc"].cfg.method == "toy-half"
    assert not grid["toy-half-nobc"].cfg.guidance.bc_term
    assert ablation_of()["toy-half-nobc"] == "toy-half"
    assert "toy-half" in main_variants() and "toy-half-nobc" not in main_variants()
    colors = {v: variants()[v].color for v in ("toy-half", "toy-half-nobc")}
    assert colors == {"toy-half": "tab:brown", "toy-half-nobc": "tab:olive"}


def test_a_learner_imitates_exactly_where_the_toy_filter_says(toy):
    cfg = tiny_config(method="toy-half")
    shape = GymTask("FetchReach-v4").info().shape
    learner = Learner(cfg, shape, resolve_guide("FetchReach-v4"))
    learner.add_episodes([reach_episode(i) for i in range(3)])
    metrics = learner.train(gradient_steps=4, env_steps=0)
    # Policy delay 2: two actor steps, each imitating 16 of its 32 samples.
    assert metrics["qfilter_fraction"] == 0.5
    assert metrics["q_guide_mean"] == 0.0
    assert metrics["bc_weight"] == 2.0
    assert metrics["bc_loss"] > 0.0


def test_a_real_run_trains_with_the_toy_method(toy, tmp_path, monkeypatch):
    monkeypatch.setenv("SHEPHERD_CACHE", str(tmp_path / "cache"))
    trainer, _ = start_run(tmp_path / "run", tiny_config(method="toy-half", steps=300))
    try:
        trainer.train()
    finally:
        trainer.close()
    rows = [json.loads(r) for r in (tmp_path / "run" / "metrics.jsonl").read_text().splitlines()]
    trained = [r for r in rows if r["kind"] == "train" and r["gradient_steps"] > 0]
    assert len(trained) == 3
    assert all(r["qfilter_fraction"] == 0.5 and r["q_guide_mean"] == 0.0 for r in trained)


def cells(variants: str) -> dict[str, Cell]:
    """The grid's cells (built, never run) of one seed on FetchReach, by variant."""
    spec = GridSpec(("FetchReach-v4",), tuple(variants.split(",")), (0,), 400)
    return {c.variant: c for c in build_cells(spec, Path("unused"))}


def reach_episode(i: int, steps: int = 10) -> Episode:
    """An episode in FetchReach's shapes (obs 10 wide, goals 3, actions 4), never solved."""
    rng = np.random.default_rng(i)
    achieved = rng.normal(size=(steps + 1, 3)).astype(np.float32)
    obs = np.concatenate([achieved, rng.normal(size=(steps + 1, 7))], 1).astype(np.float32)
    return Episode(
        episode_id=i,
        policy_version=0,
        obs=obs,
        achieved_goal=achieved,
        desired_goal=np.full((steps, 3), 100.0, np.float32),
        actions=rng.uniform(-1, 1, (steps, 4)).astype(np.float32),
        rewards=-np.ones(steps, np.float32),
        terminated=False,
        success=0.0,
    )
