"""The compiled TD3 update against the eager one: same weights and batches in, the same
networks, targets and Adam state out, for every registered guidance method; checkpoints resume
across the two.

Every test uses FetchReach's shapes with ``tiny_config``'s networks (in 13, act 4,
hidden 32-32, batch 32), so the graphs compile once for the whole file.
"""

import copy
import dataclasses

import numpy as np
import pytest
import torch

from agent.config import ConfigError, TrainConfig
from agent.episode import Episode
from agent.guidance import GuidanceMethod, method_names, method_of
from agent.learner import Learner
from agent.td3 import TensorBatch
from agent.td3_networks import TD3Networks
from controllers.guides import resolve_guide
from controllers.tasks import GymTask
from service.runs.compose import start_run
from service.runs.guide_q_store import cache_key
from tests.conftest import tiny_config

IN, ACT, BATCH = 13, 4, 32
TOLERANCE = 1e-5
"""After 20 steps the two differ by a few 1e-7 (rounding in another order)."""


def twins(precision: str = "fp32", **td3) -> tuple[TD3Networks, TD3Networks]:
    """An eager and a compiled learner with the same weights."""
    cfg = tiny_config(**{f"td3.{k}": v for k, v in td3.items()}).td3
    torch.manual_seed(0)
    eager = TD3Networks(cfg, IN, ACT, (-50.0, 0.0))
    compiled = TD3Networks(cfg, IN, ACT, (-50.0, 0.0), update="compiled", precision=precision)
    compiled.load_state_dict(eager.state_dict())
    return eager, compiled


def stacked(data: list[TensorBatch]) -> TensorBatch:
    """The batches as one ``[n, B, ...]`` batch, as a round samples them."""

    def stack(name: str) -> torch.Tensor | None:
        first = getattr(data[0], name)
        return None if first is None else torch.stack([getattr(b, name) for b in data])

    return TensorBatch(*(stack(f.name) for f in dataclasses.fields(TensorBatch)))


def flat(values: dict[str, list[torch.Tensor]]) -> dict[str, torch.Tensor]:
    """``update_stacked``'s metrics as one value per step that has it."""
    return {name: torch.cat([v.reshape(-1) for v in vs]) for name, vs in values.items()}


def batches(n: int, guidance_method: GuidanceMethod, seed: int = 1) -> list[TensorBatch]:
    g = torch.Generator().manual_seed(seed)

    def uniform(*shape: int) -> torch.Tensor:
        return torch.rand(*shape, generator=g) * 2 - 1

    return [
        TensorBatch(
            x=torch.randn(BATCH, IN, generator=g),
            action=uniform(BATCH, ACT),
            reward=-torch.rand(BATCH, generator=g).round(),
            next_x=torch.randn(BATCH, IN, generator=g),
            terminated=torch.zeros(BATCH),
            guide_action=uniform(BATCH, ACT) if guidance_method.needs_guide else None,
            # Q^G's values around Q1(s, pi(s)) at the start, so the indicator is mixed.
            q_guide=uniform(BATCH) if guidance_method.needs_guide_q else None,
        )
        for _ in range(n)
    ]


def train(
    learner: TD3Networks, data: list[TensorBatch], guidance_method: GuidanceMethod, seed: int
) -> list[dict[str, torch.Tensor]]:
    torch.manual_seed(seed)  # the target smoothing noise
    weight = 2.0 if guidance_method.needs_guide else 0.0
    return [learner.update(b, weight, guidance_method) for b in data]


def max_difference(a: TD3Networks, b: TD3Networks) -> dict[str, float]:
    """The largest absolute difference of every network's parameters and Adam's moments."""
    out = {}
    for name in ("actor", "critic", "actor_target", "critic_target"):
        pairs = zip(getattr(a, name).parameters(), getattr(b, name).parameters(), strict=True)
        out[name] = max(float((p - q).detach().abs().max()) for p, q in pairs)
    for name in ("actor_opt", "critic_opt"):
        sa, sb = getattr(a, name).state_dict()["state"], getattr(b, name).state_dict()["state"]
        assert sa.keys() == sb.keys()
        for i in sa:
            assert sa[i]["step"].dtype == sb[i]["step"].dtype
            assert float(sa[i]["step"]) == float(sb[i]["step"])
        out[name] = max(
            float((sa[i][k] - sb[i][k]).abs().max()) for i in sa for k in ("exp_avg", "exp_avg_sq")
        )
    return out


SLOW_SINGLES = [m for m in method_names() if m not in ("none", "qfilter")]
"""The single-step graphs of the other filters, left to ``-m slow``: a round runs units
(tested for every filter below), and each graph compiles for 30 s to 2 min here."""


@pytest.mark.parametrize(
    "method",
    [
        m if m not in SLOW_SINGLES else pytest.param(m, marks=pytest.mark.slow)
        for m in method_names()
    ],
)
def test_compiled_update_matches_eager_for_20_steps(method):
    guidance_method = method_of(method)
    eager, compiled = twins()
    start = copy.deepcopy(eager.actor.state_dict())
    data = batches(20, guidance_method)
    m_eager = train(eager, data, guidance_method, seed=5)
    m_compiled = train(compiled, data, guidance_method, seed=5)
    differences = max_difference(eager, compiled)
    assert max(differences.values()) < TOLERANCE, differences
    assert compiled.updates == eager.updates == 20
    moved = max(float((p - start[k]).abs().max()) for k, p in compiled.actor.state_dict().items())
    assert moved > 1e-3  # the networks did train: the agreement is not of two idle ones
    for step_eager, step_compiled in zip(m_eager, m_compiled, strict=True):
        assert step_eager.keys() == step_compiled.keys()
        for name, value in step_eager.items():
            torch.testing.assert_close(step_compiled[name], value, rtol=1e-4, atol=1e-5)
    if guidance_method.needs_guide:
        fractions = [float(m["qfilter_fraction"]) for m in m_compiled if "qfilter_fraction" in m]
        assert len(fractions) == 10 and np.mean(fractions) > 0.0


@pytest.mark.parametrize("method", method_names())
def test_units_of_steps_in_one_graph_match_eager_for_20_steps(method):
    """A round's path: pairs of steps (policy delay 2) in one graph each, and single steps
    where a call starts off a pair's start or ends inside one (3 steps, then 17)."""
    guidance_method = method_of(method)
    eager, compiled = twins()
    data = batches(20, guidance_method)
    m_eager = train(eager, data, guidance_method, seed=5)
    torch.manual_seed(5)
    weight = 2.0 if guidance_method.needs_guide else 0.0
    first = compiled.update_stacked(stacked(data[:3]), weight, guidance_method)
    second = compiled.update_stacked(stacked(data[3:]), weight, guidance_method)
    assert compiled.updates == 20
    assert max(max_difference(eager, compiled).values()) < TOLERANCE
    got = {name: torch.cat([flat(first)[name], flat(second)[name]]) for name in flat(first)}
    want = {name: torch.stack([m[name] for m in m_eager if name in m]) for name in m_eager[1]}
    assert got.keys() == want.keys()
    for name, value in want.items():
        torch.testing.assert_close(got[name], value, rtol=1e-4, atol=1e-5)


def test_the_eager_update_stacked_is_update_step_by_step_bit_for_bit():
    guidance_method = method_of("qfilter")
    eager, _ = twins()
    other = copy.deepcopy(eager)
    data = batches(6, guidance_method)
    steps = train(eager, data, guidance_method, seed=2)
    torch.manual_seed(2)
    values = flat(other.update_stacked(stacked(data), 2.0, guidance_method))
    assert values.keys() == steps[1].keys()
    for name, vs in values.items():
        assert torch.equal(vs, torch.stack([m[name] for m in steps if name in m]))
    assert max(max_difference(eager, other).values()) == 0.0


BF16_TOLERANCE = 0.25
"""bf16 against fp32 after 20 steps, in the L2 norm over a network's parameters: under a
quarter of how far fp32 moved them (about 0.02 to 0.1 here). Adam's first steps are about
``lr * sign(g)``, so an element whose small gradient bfloat16 rounds across zero moves the
other way: the largest single difference is of the order of the movement itself."""


@pytest.mark.slow
@pytest.mark.parametrize("method", method_names())
def test_bf16_matrix_products_stay_near_fp32_for_20_steps(method):
    guidance_method = method_of(method)
    _, fp32 = twins()
    _, bf16 = twins(precision="bf16")
    assert bf16.compiled is not None and bf16.compiled.hyper.bf16
    start = copy.deepcopy(fp32.state_dict())
    data = stacked(batches(20, guidance_method))
    weight = 2.0 if guidance_method.needs_guide else 0.0
    for learner in (fp32, bf16):
        torch.manual_seed(5)
        learner.update_stacked(data, weight, guidance_method)
    for name in ("actor", "critic", "actor_target", "critic_target"):
        ours, theirs = getattr(fp32, name).state_dict(), getattr(bf16, name).state_dict()
        moved = sum(float((ours[k] - start[name][k]).pow(2).sum()) for k in ours) ** 0.5
        difference = sum(float((ours[k] - theirs[k]).pow(2).sum()) for k in ours) ** 0.5
        # bf16 did run (it differs by far more than fp32's rounding), and stayed close.
        assert 1e-4 * moved < difference < BF16_TOLERANCE * moved, (name, difference, moved)


def test_bf16_needs_the_compiled_update():
    with pytest.raises(ConfigError, match="td3_precision 'bf16' needs td3_update 'compiled'"):
        TrainConfig.build({"td3_precision": "bf16", "td3_update": "eager"})
    # Named alone, bf16 brings the compiled update, by spec and by flag.
    assert TrainConfig.build({"td3_precision": "bf16"}).td3_update == "compiled"
    flagged = TrainConfig.build({}).with_overrides({"td3_precision": "bf16"})
    assert flagged.td3_update == "compiled"
    assert TrainConfig.build({}).with_overrides({"seed": 3}).td3_update == "eager"
    with pytest.raises(ValueError, match="needs td3_update 'compiled'"):
        TD3Networks(tiny_config().td3, IN, ACT, None, precision="bf16")
    assert TrainConfig.build({"td3_update": "compiled", "td3_precision": "bf16"}).td3_precision


def test_a_zero_bc_weight_leaves_the_bc_term_out_as_eager_does():
    guidance_method = method_of("linear")
    eager, compiled = twins()
    data = batches(4, guidance_method)
    for learner in (eager, compiled):
        torch.manual_seed(3)
        metrics = [learner.update(b, 0.0, guidance_method) for b in data]
        assert "bc_loss" not in metrics[1] and "actor_loss" in metrics[1]
    assert max(max_difference(eager, compiled).values()) < TOLERANCE


@pytest.mark.parametrize("first", ["eager", "compiled"])
def test_a_checkpoint_resumes_with_the_other_update(first):
    """Ten steps with one update, a checkpoint, ten with the other: the same as twenty
    with the eager update alone."""
    guidance_method = method_of("qfilter")
    eager, compiled = twins()
    reference = copy.deepcopy(eager)
    data = batches(20, guidance_method, seed=7)
    train(reference, data, guidance_method, seed=11)
    before, after = (eager, compiled) if first == "eager" else (compiled, eager)
    train(before, data[:10], guidance_method, seed=11)
    rng = torch.get_rng_state()
    state = before.state_dict()
    assert state.keys() == reference.state_dict().keys()
    after.load_state_dict(copy.deepcopy(state))
    torch.set_rng_state(rng)
    weight = 2.0
    for b in data[10:]:
        after.update(b, weight, guidance_method)
    assert after.updates == 20
    assert max(max_difference(reference, after).values()) < TOLERANCE


def test_warm_up_compiles_without_touching_weights_optimiser_or_rng():
    guidance_method = method_of("qfilter")
    _, compiled = twins()
    assert compiled.compiled is not None
    weights = copy.deepcopy(compiled.state_dict())
    rng = torch.get_rng_state()
    compiled.warm_up(BATCH, guidance_method, guide_q=True)
    assert torch.equal(torch.get_rng_state(), rng)
    for name in ("actor", "critic", "actor_target", "critic_target"):
        for key, value in getattr(compiled, name).state_dict().items():
            assert torch.equal(value, weights[name][key]), (name, key)
    for state in compiled.critic_opt.state.values():
        assert float(state["step"]) == 0.0 and not state["exp_avg"].any()
    graphs = torch._dynamo.utils.counters["stats"]["unique_graphs"]
    compiled.update_stacked(
        stacked(batches(4, guidance_method)), 2.0, guidance_method
    )  # a round's units
    assert torch._dynamo.utils.counters["stats"]["unique_graphs"] == graphs  # no recompile
    compiled.warm_up(BATCH, guidance_method, guide_q=True, units=False)
    graphs = torch._dynamo.utils.counters["stats"]["unique_graphs"]
    train(compiled, batches(4, guidance_method), guidance_method, seed=0)  # update's single steps
    assert torch._dynamo.utils.counters["stats"]["unique_graphs"] == graphs


def reach_episodes(n: int, rng: np.random.Generator) -> list[Episode]:
    """Random episodes in FetchReach's shapes (obs 10, goals 3, actions 4)."""
    reward_fn = GymTask("FetchReach-v4").info().shape.reward_fn
    assert reward_fn is not None
    episodes = []
    for i in range(n):
        ag = rng.normal(size=(11, 3)).astype(np.float32)
        dg = np.tile(rng.normal(size=3), (10, 1)).astype(np.float32)
        episodes.append(
            Episode(
                episode_id=i,
                policy_version=0,
                obs=np.concatenate([ag, rng.normal(size=(11, 7))], 1).astype(np.float32),
                achieved_goal=ag,
                desired_goal=dg,
                actions=rng.uniform(-1, 1, (10, 4)).astype(np.float32),
                rewards=np.asarray(reward_fn(ag[1:], dg), np.float32),
                terminated=False,
                success=0.0,
            )
        )
    return episodes


def test_learners_with_either_update_train_alike_and_resume_each_other():
    shape = GymTask("FetchReach-v4").info().shape
    guide = resolve_guide("FetchReach-v4")
    episodes = reach_episodes(8, np.random.default_rng(0))
    learners = {}
    for update in ("eager", "compiled"):
        learner = Learner(tiny_config(method="linear", td3_update=update), shape, guide)
        learner.add_episodes(episodes)
        learner.train(20, env_steps=100)
        learners[update] = learner
    eager, compiled = learners["eager"], learners["compiled"]
    assert max(max_difference(eager.td3, compiled.td3).values()) < TOLERANCE
    resumed = Learner(tiny_config(method="linear"), shape, guide)
    resumed.load_state_dict(compiled.state_dict())
    rng = torch.get_rng_state()  # both draw their noise from torch's one generator
    a = eager.train(20, env_steps=200)
    torch.set_rng_state(rng)
    b = resumed.train(20, env_steps=200)
    assert a.keys() == b.keys()
    assert a["critic_loss"] == pytest.approx(b["critic_loss"], rel=1e-4)
    assert max(max_difference(eager.td3, resumed.td3).values()) < TOLERANCE


def test_a_compiled_run_trains_and_resumes(tmp_path, monkeypatch):
    monkeypatch.setenv("SHEPHERD_CACHE", str(tmp_path / "cache"))
    cfg = tiny_config(td3_update="compiled", steps=200)
    trainer, resumed = start_run(tmp_path / "run", cfg)
    try:
        assert not resumed and trainer.learner.td3.compiled is not None
        assert trainer.train() is not None
    finally:
        trainer.close()
    trainer, resumed = start_run(tmp_path / "run", None, resume=True, overrides={"steps": 400})
    try:
        assert resumed and trainer.counters.env_steps == 200
        last = trainer.train()
        assert last is not None and last["env_steps"] == 400
        assert trainer.learner.td3.updates == 80  # 4 rounds of 20, the first two restored
    finally:
        trainer.close()


def test_the_setting_is_checked_and_leaves_q_g_cache_key_alone():
    with pytest.raises(ConfigError, match="td3_update"):
        TrainConfig.build({"td3_update": "fast"})
    cfg = TrainConfig.build({"task": "FetchPush-v4", "method": "qfilter"})
    guide = resolve_guide("FetchPush-v4")
    assert cache_key(cfg.with_overrides({"td3_update": "compiled"}), guide) == cache_key(cfg, guide)
