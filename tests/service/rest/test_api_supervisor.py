"""Job specs with supervisor settings over REST: each estimator's own, and the flat section
of earlier versions (every estimator's settings in one), as stored job rows hold it."""

import pytest

from tests.agent.test_supervisor_config import FLAT
from tests.service.live import ThreadServer, tiny_spec


@pytest.fixture(scope="module")
def idle(tmp_path_factory):
    with ThreadServer(tmp_path_factory.mktemp("idle"), max_jobs=0) as server:
        yield server


def submit(idle, supervisor):
    return idle.client().post("/jobs", json={**tiny_spec(), "supervisor": supervisor})


def test_a_job_with_an_estimators_settings_keeps_them(idle):
    answer = submit(idle, {"enabled": True, "estimator": "value", "calibration_episodes": 20})
    assert answer.status_code == 201
    job = idle.client().get(f"/jobs/{answer.json()['id']}").json()
    sc = job["spec"]["supervisor"]
    assert (sc["estimator"], sc["calibration_episodes"], sc["perturb_steps"]) == ("value", 20, 20)
    assert "lookahead" not in sc


def test_a_flat_section_is_accepted_with_its_meaning(idle):
    answer = submit(idle, {**FLAT, "estimator": "classifier", "classifier_epochs": 7})
    assert answer.status_code == 201
    sc = answer.json()["spec"]["supervisor"]
    assert (sc["estimator"], sc["classifier_epochs"], sc["enabled"]) == ("classifier", 7, True)
    assert "calibration_episodes" not in sc and "starts" not in sc


@pytest.mark.parametrize(
    ("supervisor", "detail"),
    [
        ({**FLAT, "calibration_episodes": 20}, "supervisor.calibration_episodes: a setting of"),
        ({"estimator": "value", "calibration_episodes": 2}, "supervisor.calibration_episodes"),
        ({"estimator": "lyapunov"}, "supervisor.estimator: 'lyapunov' is not one of"),
        # As JSON, strictly: false is not a number, in any estimator's settings.
        ({"estimator": "classifier", "perturb_steps": False}, "supervisor.perturb_steps"),
        ({"estimator": "value", "calibration_episodes": "20"}, "supervisor.calibration_episodes"),
    ],
)
def test_a_bad_supervisor_setting_is_refused_naming_it(idle, supervisor, detail):
    answer = submit(idle, supervisor)
    assert answer.status_code == 422 and detail in answer.json()["detail"]
