"""An estimator registered from this file alone trains a supervised CartPoleGoal run.

The toy says every state has the same margin, chosen by its one setting, and is fitted
with no data: at -1 every state is at the edge and the guide acts on every step; at 1 no
state is, and the guide never takes over. Its settings come with it: registering the
estimator makes them a ``supervisor`` section that configs accept, dump and describe.
Local collection only: worker processes cannot import a test file."""

from __future__ import annotations

import json
from collections.abc import Iterator
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any, Literal

import numpy as np
import pytest
from pydantic import Field

from agent.config import TrainConfig
from agent.supervisor_config import SupervisorConfig
from controllers.guides import Guide
from service.runs.compose import start_run
from supervisor.estimate import RoAEstimate
from supervisor.estimators import (
    FitContext,
    Fitted,
    register_estimator,
    roa_report,
    unregister_estimator,
)
from supervisor.estimators.registry import stored_record
from tests.conftest import tiny_config


class ToySettings(SupervisorConfig):
    """A margin the same everywhere."""

    estimator: Literal["toy"] = "toy"
    toy_margin: float = Field(0.5, description="The margin of every state.")


@dataclass(frozen=True)
class ToyEstimate:
    value: float

    def margin(self, obs: np.ndarray, goal: np.ndarray) -> np.ndarray:
        return np.full(len(obs), self.value)


@dataclass(frozen=True)
class ToyReport:
    margin: float

    def describe(self) -> str:
        return f"toy estimate: margin {self.margin} everywhere"

    def to_json(self) -> dict[str, Any]:
        return {"estimator": "toy", "report": asdict(self)}


class ToyKind:
    name = "toy"
    settings = ToySettings
    wire_fields = frozenset({"margin"})

    def load_or_fit(self, ctx: FitContext, settings: ToySettings, run_dir: Path | None):
        record = stored_record(run_dir)
        report = ToyReport(settings.toy_margin) if record is None else self.read_report(record)
        return Fitted(ToyEstimate(report.margin), report, default_takeover_margin=0.2)

    def describe(self, estimate: RoAEstimate, env_id: str, guide: Guide):
        return ({"margin": estimate.value}, {}) if isinstance(estimate, ToyEstimate) else None

    def check_wire(self, fields, arrays, judge_action):
        return fields

    def rebuild(self, fields, arrays, env_id, guide):
        return ToyEstimate(fields["margin"])

    def prepare_worker(self) -> None:
        pass

    def read_report(self, record: dict[str, Any]) -> ToyReport:
        return ToyReport(**record["report"])


@pytest.fixture(autouse=True)
def toy_registered(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> Iterator[None]:
    monkeypatch.setenv("SHEPHERD_CACHE", str(tmp_path / "cache"))
    register_estimator(ToyKind())
    yield
    unregister_estimator("toy")


def rows(run: Path, kind: str) -> list[dict]:
    lines = (run / "metrics.jsonl").read_text().splitlines()
    return [r for r in map(json.loads, lines) if r["kind"] == kind]


@pytest.mark.parametrize(("margin", "fraction"), [(-1.0, 1.0), (1.0, 0.0)])
def test_a_toy_estimator_decides_the_takeovers_of_a_run(tmp_path: Path, margin, fraction) -> None:
    settings = {"supervisor.enabled": True, "supervisor.toy_margin": margin}
    cfg = tiny_config(
        task="CartPoleGoal-v0", steps=300, **{"supervisor.estimator": "toy"}, **settings
    )
    assert isinstance(cfg.supervisor, ToySettings)
    run = tmp_path / "run"
    trainer, _ = start_run(run, cfg)
    try:
        trainer.train()
    finally:
        trainer.close()
    train = rows(run, "train")
    assert len(train) == 3
    assert all(r["takeover_fraction"] == fraction for r in train)
    record = json.loads((run / "roa.json").read_text())
    assert roa_report(record).describe() == f"toy estimate: margin {margin} everywhere"


def test_a_toy_estimators_settings_come_with_it_and_round_trip(tmp_path: Path) -> None:
    cfg = TrainConfig().with_overrides(
        {"supervisor.toy_margin": -0.5, "supervisor.estimator": "toy"}
    )
    assert cfg.supervisor == ToySettings(toy_margin=-0.5)
    assert TrainConfig.build(cfg.model_dump(mode="json")) == cfg
    section = TrainConfig.model_json_schema()["properties"]["supervisor"]
    help_ = section["anyOf"][-1]["properties"]["estimator"]["description"]
    assert "'risk': a learned critic" in help_ and "'toy': A margin the same everywhere." in help_
