"""The service imports a job's guide by import path only from the modules it allows:
the import runs that module's code in the service's process."""

from __future__ import annotations

import pytest

from agent.config import ConfigError
from service.rest.admission import guide_module_allowed
from service.settings import ServiceSettings
from tests.service.live import TOKEN, ThreadServer, tiny_spec

GUIDE_MODULE = """
from pathlib import Path

Path("imported.marker").write_text("the module ran")


def straight_to_goal(obs, goal):
    import numpy as np

    delta = np.asarray(goal)[..., :3] - np.asarray(obs)[..., :3]
    return np.concatenate([np.clip(10 * delta, -1, 1), np.zeros_like(delta[..., :1])], -1)
"""


def guided(guide: str) -> dict:
    return {**tiny_spec(), "method": "linear", "guidance": {"guide": guide}}


def test_module_names_match_whole_packages():
    assert guide_module_allowed("pkg.guides:fn", ["pkg"])
    assert guide_module_allowed("pkg:fn", ["pkg"])
    assert guide_module_allowed("pkg.guides:fn", ["pkg.guides"])
    assert not guide_module_allowed("pkgx.guides:fn", ["pkg"])
    assert not guide_module_allowed("pkg.guides:fn", ["pkg.guides.sub"])
    assert not guide_module_allowed("pkg:fn", [])


def test_a_guide_outside_the_allowed_modules_is_refused_without_being_imported(
    tmp_path, monkeypatch
):
    monkeypatch.chdir(tmp_path)  # where load_by_path would find the module
    (tmp_path / "user_guides_refused.py").write_text(GUIDE_MODULE)
    with ThreadServer(tmp_path / "data", max_jobs=0) as server:
        http = server.client()
        answer = http.post("/jobs", json=guided("user_guides_refused:straight_to_goal"))
        assert answer.status_code == 422
        detail = answer.json()["detail"]
        assert detail.startswith("guidance.guide: 'user_guides_refused:straight_to_goal' is not")
        assert "allowed: none" in detail and "--guide-module" in detail
        assert http.get("/jobs").json()["total"] == 0
    assert not (tmp_path / "imported.marker").exists()


def test_a_guide_in_an_allowed_module_is_accepted(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    (tmp_path / "user_guides_allowed.py").write_text(GUIDE_MODULE)
    with ThreadServer(
        tmp_path / "data", max_jobs=0, guide_modules=("user_guides_allowed",)
    ) as server:
        http = server.client()
        answer = http.post("/jobs", json=guided("user_guides_allowed:straight_to_goal"))
        assert answer.status_code == 201, answer.text
        assert answer.json()["spec"]["guidance"]["guide"] == "user_guides_allowed:straight_to_goal"
        # Allowed, it is still checked: a name the module lacks is refused by field.
        missing = http.post("/jobs", json=guided("user_guides_allowed:nothing_here"))
        assert missing.status_code == 422
        assert missing.json()["detail"].startswith("guidance.guide: module 'user_guides_allowed'")
    assert (tmp_path / "imported.marker").exists()


@pytest.mark.parametrize("name", ["", "pkg-name", "pkg..mod", "pkg.mod:fn"])
def test_a_bad_module_name_is_refused_at_start(tmp_path, name):
    with pytest.raises(ConfigError, match="guide_modules"):
        ServiceSettings.build(data_dir=tmp_path, token=TOKEN, guide_modules=(name,))
