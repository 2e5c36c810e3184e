"""The app factory and its lifespan, without a server: building opens nothing; starting
opens in order (data directory lock, store, runner) and stopping closes in reverse."""

from __future__ import annotations

from contextlib import contextmanager
from pathlib import Path
from typing import Any

import pytest
from fastapi.testclient import TestClient

import service.rest.app as app_module
from service.rest import create_app
from service.rest.routes import RESOURCES
from service.settings import ServiceSettings
from service.transport.router import RouterError


def _settings(data_dir: Path) -> ServiceSettings:
    return ServiceSettings.build(data_dir=data_dir, token="t", max_jobs=0)


def test_building_the_app_and_its_schema_opens_nothing(tmp_path):
    data_dir = tmp_path / "absent"
    app = create_app(_settings(data_dir))
    app.openapi()
    assert not data_dir.exists()
    assert not hasattr(app.state, "store")
    assert not hasattr(app.state, "runner")


class _Recorder:
    """Stands in for the data directory lock, the store and the runner, noting each call."""

    def __init__(self, fail_start: BaseException | None = None) -> None:
        self.calls: list[str] = []
        self.fail_start = fail_start

    @contextmanager
    def lock(self, data_dir: Path) -> Any:
        self.calls.append("lock taken")
        try:
            yield
        finally:
            self.calls.append("lock released")

    def store(self, path: Path) -> Any:
        recorder = self

        class Store:
            def __init__(self) -> None:
                recorder.calls.append("store opened")

            def close(self) -> None:
                recorder.calls.append("store closed")

        return Store()

    def runner(self, store: Any, settings: Any) -> Any:
        recorder = self

        class Runner:
            def start(self) -> None:
                recorder.calls.append("runner started")
                if recorder.fail_start is not None:
                    raise recorder.fail_start

            def shutdown(self) -> None:
                recorder.calls.append("runner shut down")

        return Runner()


@pytest.fixture
def recorder(monkeypatch):
    rec = _Recorder()
    monkeypatch.setattr(app_module, "exclusive_data_dir", rec.lock)
    monkeypatch.setattr(app_module, "JobStore", rec.store)
    monkeypatch.setattr(app_module, "JobRunner", rec.runner)
    return rec


def test_lifespan_opens_in_order_and_closes_in_reverse(recorder, tmp_path):
    app = create_app(_settings(tmp_path))
    with TestClient(app):
        assert recorder.calls == ["lock taken", "store opened", "runner started"]
        assert app.state.reader is not None
    assert recorder.calls[3:] == ["runner shut down", "store closed", "lock released"]


def test_a_runner_that_cannot_start_closes_the_store_and_is_kept_for_serve(recorder, tmp_path):
    recorder.fail_start = RouterError("tcp/127.0.0.1:1: port taken")
    app = create_app(_settings(tmp_path))
    with pytest.raises(RouterError), TestClient(app):
        pass
    assert recorder.calls == [
        "lock taken",
        "store opened",
        "runner started",
        "store closed",
        "lock released",
    ]
    assert isinstance(app.state.startup_error, RouterError)


def test_one_apirouter_per_resource_in_the_documented_order(tmp_path):
    owned = [
        [(sorted(route.methods)[0], route.path) for route in routes.routes] for routes in RESOURCES
    ]
    assert owned == [
        [("POST", "/jobs"), ("GET", "/jobs"), ("GET", "/jobs/{job_id}")],
        [("GET", "/jobs/{job_id}/metrics")],
        [("GET", "/jobs/{job_id}/events"), ("GET", "/events")],
        [("GET", "/jobs/{job_id}/plot.png")],
        [("GET", "/jobs/{job_id}/roa.png")],
        [("GET", "/jobs/{job_id}/video")],
        [("GET", "/jobs/{job_id}/log")],
        [
            ("POST", "/jobs/{job_id}/stop"),
            ("POST", "/jobs/{job_id}/resume"),
            ("DELETE", "/jobs/{job_id}"),
        ],
        [("GET", "/jobs/{job_id}/worker-token"), ("GET", "/workers")],
        [("GET", "/healthz")],
        [("GET", "/compare/curves"), ("GET", "/compare/curves.csv")],
        [("GET", "/"), ("GET", "/job/{job_id}"), ("GET", "/compare"), ("POST", "/logout")],
    ]
    paths = list(create_app(_settings(tmp_path)).openapi()["paths"])
    assert paths == [
        "/jobs",
        "/jobs/{job_id}",
        "/jobs/{job_id}/metrics",
        "/jobs/{job_id}/events",
        "/jobs/{job_id}/plot.png",
        "/jobs/{job_id}/roa.png",
        "/jobs/{job_id}/video",
        "/jobs/{job_id}/log",
        "/jobs/{job_id}/stop",
        "/jobs/{job_id}/resume",
        "/jobs/{job_id}/worker-token",
        "/workers",
        "/healthz",
        "/compare/curves",
        "/compare/curves.csv",
    ]
