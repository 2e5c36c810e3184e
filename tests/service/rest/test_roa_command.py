"""The command ``GET /jobs/{id}/roa.png`` runs asks for the run's own estimate: the
settings its flags give are the run's, whatever they are, so the cache finds the estimate
the run was supervised by."""

from pathlib import Path

import pytest

from clients.cli import build_parser
from clients.cli.roa import estimate_settings
from service.rest.routes.roa import roa_command
from supervisor.estimators.model import ModelSupervisorConfig
from tests.service.live import tiny_spec

ESTIMATE_FIELDS = ("starts", "lookahead", "check_samples", "conservatism_samples")


@pytest.mark.parametrize(
    "own",
    [
        {"check_samples": 30, "conservatism_samples": 50},  # unequal: one flag cannot say it
        {"check_samples": 40, "conservatism_samples": 40, "starts": 3, "lookahead": 0},
        {},
    ],
)
def test_the_slice_is_drawn_from_the_runs_own_estimate(own: dict[str, int], tmp_path: Path) -> None:
    spec = tiny_spec(
        task="CartPoleGoal-v0",
        **{"supervisor.enabled": True, **{f"supervisor.{k}": v for k, v in own.items()}},
    )
    cmd = roa_command(spec, tmp_path / "run", tmp_path / "roa.png")
    assert cmd[1:4] == ["-m", "clients.cli", "roa"]
    asked = estimate_settings(build_parser().parse_args(cmd[3:]))
    run = ModelSupervisorConfig.model_validate(spec["supervisor"])
    assert {k: getattr(asked, k) for k in ESTIMATE_FIELDS} == {
        k: getattr(run, k) for k in ESTIMATE_FIELDS
    }


def test_a_specific_sample_flag_overrides_samples() -> None:
    argv = ["roa", "estimate", "--task", "CartPoleGoal-v0", "--samples", "30"]
    asked = estimate_settings(build_parser().parse_args([*argv, "--conservatism-samples", "70"]))
    assert (asked.check_samples, asked.conservatism_samples) == (30, 70)
