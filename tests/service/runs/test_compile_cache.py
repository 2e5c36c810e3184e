"""One cache root, and the compiled update's kernels kept under it."""

import os

from service.runs.cache import INDUCTOR_ENV, cache_root, inductor_default, use_compile_cache
from service.runs.guide_check import cache_dir as guide_check_dir
from service.runs.guide_q_store import cache_dir as guide_q_dir
from service.runs.roa_store import cache_dir as roa_dir


def test_every_cache_lives_under_one_root(tmp_path, monkeypatch):
    monkeypatch.setenv("SHEPHERD_CACHE", str(tmp_path))
    assert cache_root() == tmp_path
    assert {guide_q_dir(), guide_check_dir(), roa_dir()} == {
        tmp_path / "guide_q",
        tmp_path / "guide_check",
        tmp_path / "roa",
    }


def test_the_root_defaults_to_the_users_cache(monkeypatch, tmp_path):
    monkeypatch.delenv("SHEPHERD_CACHE", raising=False)
    monkeypatch.setenv("HOME", str(tmp_path))
    assert cache_root() == tmp_path / ".cache" / "shepherd"


def test_inductor_is_pointed_under_the_root(tmp_path, monkeypatch):
    monkeypatch.setenv("SHEPHERD_CACHE", str(tmp_path))
    monkeypatch.delenv(INDUCTOR_ENV, raising=False)
    assert use_compile_cache() == tmp_path / "inductor"
    assert os.environ[INDUCTOR_ENV] == str(tmp_path / "inductor")
    assert (tmp_path / "inductor").is_dir()


def test_inductors_own_default_counts_as_unset(tmp_path, monkeypatch):
    """torch writes its default into the variable the first time it looks, so that value
    is not a choice of the user's."""
    monkeypatch.setenv("SHEPHERD_CACHE", str(tmp_path))
    monkeypatch.setenv(INDUCTOR_ENV, inductor_default())
    assert use_compile_cache() == tmp_path / "inductor"


def test_a_folder_the_user_chose_is_kept(tmp_path, monkeypatch):
    mine = tmp_path / "mine"
    monkeypatch.setenv("SHEPHERD_CACHE", str(tmp_path / "root"))
    monkeypatch.setenv(INDUCTOR_ENV, str(mine))
    assert use_compile_cache() == mine
    assert os.environ[INDUCTOR_ENV] == str(mine)
    assert not (tmp_path / "root" / "inductor").exists()
