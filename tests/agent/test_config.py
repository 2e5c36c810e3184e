import pytest

from agent.config import ConfigError, TrainConfig


def test_defaults_are_the_papers():
    cfg = TrainConfig()
    assert cfg.td3.gamma == 0.98
    assert cfg.td3.hidden == (400, 300)
    assert cfg.td3.actor_lr == cfg.td3.critic_lr == 1e-3
    assert cfg.td3.batch_size == 100
    assert cfg.td3.action_l2 == 0.01
    assert cfg.replay.capacity == 1_000_000
    assert cfg.replay.her_k == 4
    assert cfg.schedule.train_every == cfg.schedule.gradient_steps == 1000
    assert cfg.schedule.eval_every == 20_000
    assert cfg.schedule.test_set_size == 100


@pytest.mark.parametrize(
    ("data", "field"),
    [
        ({"td3": {"gamma": 1.5}}, "td3.gamma"),
        ({"td3": {"hidden": [400, 0]}}, "hidden"),
        ({"steps": 0}, "steps"),
        ({"replay": {"her_k": -1}}, "replay.her_k"),
        ({"exploration": {"random_eps": 2}}, "exploration.random_eps"),
        ({"td3": {"gama": 0.9}}, "td3.gama: unknown setting"),
        ({"method": "dagger"}, "method"),
    ],
)
def test_bad_values_name_the_field(data, field):
    with pytest.raises(ConfigError, match=field.replace(".", r"\.")):
        TrainConfig.build(data)


def test_overrides_by_dotted_key_are_validated():
    cfg = TrainConfig().with_overrides({"td3.gamma": 0.95, "steps": 5})
    assert cfg.td3.gamma == 0.95 and cfg.steps == 5
    with pytest.raises(ConfigError, match="unknown setting 'td3.nope'"):
        cfg.with_overrides({"td3.nope": 1})
    with pytest.raises(ConfigError, match="td3.tau"):
        cfg.with_overrides({"td3.tau": "fast"})


def test_config_is_frozen_and_round_trips_through_json():
    cfg = TrainConfig().with_overrides({"seed": 3})
    assert TrainConfig.build(cfg.model_dump(mode="json")) == cfg
    with pytest.raises(Exception, match="frozen"):
        cfg.seed = 4  # type: ignore[misc]


def test_a_guide_without_a_method_trains_with_the_guided_default():
    from agent.guidance import GUIDED_DEFAULT_METHOD

    assert GUIDED_DEFAULT_METHOD == "qfilter-min"
    guide = {"guidance": {"guide": "my_guides:pid"}}
    assert TrainConfig.build({}).method == "none"  # no guide named: unguided
    assert TrainConfig.build(guide).method == GUIDED_DEFAULT_METHOD  # a REST spec
    assert TrainConfig.build({**guide, "method": "naive"}).method == "naive"
    # The command line: --guide on the defaults, or on a --config that named a method.
    flags = {"guidance.guide": "my_guides:pid"}
    assert TrainConfig.build({}).with_overrides(flags).method == GUIDED_DEFAULT_METHOD
    assert TrainConfig.build({"method": "linear"}).with_overrides(flags).method == "linear"
    assert TrainConfig.build({}).with_overrides({**flags, "method": "qfilter"}).method == "qfilter"
    # A stored run keeps its method on resume.
    stored = TrainConfig.build({"method": "qfilter", **guide})
    assert stored.with_overrides({"steps": 5}).method == "qfilter"


def test_the_guided_default_holds_under_strict_json_validation_too():
    import json

    spec = TrainConfig.build({}).model_dump(mode="json")
    assert TrainConfig.model_validate_json(json.dumps(spec), strict=True).method == "none"
    del spec["method"]
    spec["guidance"]["guide"] = "my_guides:pid"
    assert TrainConfig.model_validate_json(json.dumps(spec), strict=True).method == "qfilter-min"
