"""The REST service on a real uvicorn server on loopback, with real job processes."""

import json
import os
import signal
import threading

import numpy as np
import pytest
import torch

from clients.client import ServiceError, ShepherdClient
from service.store import JobStore
from tests.service.live import TOKEN, ThreadServer, tiny_spec, wait_for

PROBLEM = "application/problem+json"


def test_jobs_train_to_the_end_or_fail_with_their_reason(tmp_path):
    with ThreadServer(tmp_path / "data", max_jobs=2, poll_seconds=0.2) as server:
        http = server.client()
        good = http.post("/jobs", json=tiny_spec()).json()
        # Adam moves each weight by about its learning rate: at 1e30 the critics overflow
        # float32 in the first round that trains (200 steps); the checkpoint at 100 is kept.
        nan = http.post(
            "/jobs",
            json=tiny_spec(
                **{"td3.critic_lr": 1e30, "td3.actor_lr": 1e30, "schedule.learning_starts": 200}
            ),
        ).json()
        assert good["status"] == "queued" and good["progress"]["total_steps"] == 200

        def ended(job_id):
            job = http.get(f"/jobs/{job_id}").json()
            return job if job["status"] in ("succeeded", "failed") else None

        done = wait_for("the tiny job", lambda: ended(good["id"]))
        failed = wait_for("the diverging job", lambda: ended(nan["id"]))

        assert done["status"] == "succeeded", done["reason"]
        p = done["progress"]
        assert (p["env_steps"], p["fraction"], p["success_rate_at"]) == (200, 1.0, 200)
        assert 0.0 <= p["success_rate"] <= 1.0 and p["eta_seconds"] == 0.0
        assert done["attempts"] == 1 and done["spec"]["td3"]["hidden"] == [32, 32]

        assert failed["status"] == "failed"
        assert "critic_loss" in failed["reason"] and "not finite" in failed["reason"]
        state = torch.load(
            server.settings.data_dir / "runs" / nan["id"] / "checkpoint.pt", weights_only=True
        )
        assert state["counters"]["env_steps"] == 100
        critic = state["learner"]["td3"]["critic"]
        assert all(bool(np.all(np.isfinite(t.numpy()))) for t in critic.values())

        # Metrics: every row once, however small the pages.
        rows = http.get(f"/jobs/{good['id']}/metrics").json()["rows"]
        assert [r["env_steps"] for r in rows if r["kind"] == "train"] == [100, 200]
        assert [r["env_steps"] for r in rows if r["kind"] == "eval"] == [100, 200]
        paged, after = [], 0
        while after is not None:
            page = http.get(
                f"/jobs/{good['id']}/metrics", params={"after_step": after, "limit": 1}
            ).json()
            paged += page["rows"]
            after = page["next_after_step"]
        assert paged == rows
        evals = http.get(f"/jobs/{good['id']}/metrics", params={"kind": "eval"}).json()["rows"]
        assert evals == [r for r in rows if r["kind"] == "eval"]

        # Events: resumed after row 2, the later rows, the status, the end.
        with http.stream(
            "GET", f"/jobs/{good['id']}/events", headers={"Last-Event-ID": "2"}
        ) as stream:
            assert stream.headers["content-type"].startswith("text/event-stream")
            text = "".join(stream.iter_text())
        events = [block for block in text.split("\n\n") if block.strip()]
        ids = [
            line.removeprefix("id: ")
            for b in events
            for line in b.splitlines()
            if line.startswith("id: ")
        ]
        assert ids == [str(n) for n in range(3, len(rows) + 1)]
        assert "event: status" in events[-2] and '"succeeded"' in events[-2]
        assert events[-1].startswith("event: end")

        # The Python client reads the same stream, pages and plot.
        with ShepherdClient(server.url, token=TOKEN) as client:
            streamed = list(client.events(good["id"], last_event_id=2))
            assert [e for e, _, _ in streamed] == ["metrics"] * (len(rows) - 2) + ["status", "end"]
            assert [d for e, _, d in streamed if e == "metrics"] == rows[2:]
            assert streamed[-2][2]["progress"]["env_steps"] == 200
            assert client.metrics(good["id"]) == rows
            assert client.plot(good["id"])[:4] == b"\x89PNG"
            with pytest.raises(ServiceError, match="no job 'j000000000000'"):
                list(client.events("j000000000000"))

        png = http.get(f"/jobs/{good['id']}/plot.png")
        assert png.headers["content-type"] == "image/png" and png.content[:4] == b"\x89PNG"

        assert http.get("/workers").json()["workers"] == []
        assert http.post(f"/jobs/{good['id']}/stop").status_code == 409
        assert http.delete(f"/jobs/{good['id']}").status_code == 204
        assert not (server.settings.data_dir / "runs" / good["id"]).exists()
        gone = http.get(f"/jobs/{good['id']}")
        assert gone.status_code == 404 and gone.headers["content-type"] == PROBLEM


@pytest.fixture(scope="module")
def idle(tmp_path_factory):
    """A service that accepts jobs and starts none (max_jobs 0): the API without training."""
    with ThreadServer(tmp_path_factory.mktemp("idle"), max_jobs=0) as server:
        yield server


MUTATING = [
    ("POST", "/jobs"),
    ("POST", "/jobs/j000000000000/stop"),
    ("DELETE", "/jobs/j000000000000"),
]
READING = [
    ("GET", "/jobs"),
    ("GET", "/jobs/j000000000000"),
    ("GET", "/jobs/j000000000000/metrics"),
    ("GET", "/jobs/j000000000000/events"),
    ("GET", "/jobs/j000000000000/plot.png"),
    ("GET", "/workers"),
]


@pytest.mark.parametrize(("method", "path"), MUTATING + READING)
def test_every_endpoint_but_health_needs_the_token(idle, method, path):
    no_token = idle.client(token=None).request(method, path, json=tiny_spec())
    assert no_token.status_code == 401
    assert no_token.headers["content-type"] == PROBLEM
    assert no_token.headers["www-authenticate"] == "Bearer"
    assert "bearer token is required" in no_token.json()["detail"]
    wrong = idle.client(token="not-" + TOKEN).request(method, path, json=tiny_spec())
    assert wrong.status_code == 403 and "wrong" in wrong.json()["detail"]
    assert idle.client(token=None).get("/healthz").json()["status"] == "ok"


def test_open_reads_serve_gets_without_the_token_but_not_writes(tmp_path):
    with ThreadServer(tmp_path / "data", max_jobs=0, open_reads=True) as server:
        anyone = server.client(token=None)
        assert anyone.get("/jobs").json()["total"] == 0
        assert anyone.get("/workers").status_code == 200
        assert anyone.post("/jobs", json=tiny_spec()).status_code == 401
        assert server.client().post("/jobs", json=tiny_spec()).status_code == 201


@pytest.mark.parametrize(
    ("body", "detail"),
    [
        ({"td3": {"gamma": 1.5}}, "td3.gamma: Input should be less than 1"),
        ({"td3": {"gama": 0.9}}, "td3.gama: unknown setting"),
        ({"method": "dagger"}, "method: Input should be"),
        ({"steps": 0}, "steps: Input should be greater than or equal to 1"),
        ({"task": "FetchPsh-v4"}, "task: unknown task 'FetchPsh-v4'; did you mean FetchPush-v4"),
        ({"task": "Pendulum-v1", "method": "linear"}, "guidance.guide: no built-in guide"),
        ([1, 2], "body: Input should be an object"),
        (
            {"guidance": {"random_prob": False}},
            "guidance.random_prob: Input should be a valid number",
        ),
        ({"steps": "5"}, "steps: Input should be a valid integer"),
        ({"seed": 2**53}, "seed: Input should be less than or equal to 9007199254740991"),
        (
            {"supervisor": {"estimator": "classifier", "classifier_hidden": [0]}},
            "supervisor: classifier_hidden: every layer width must be positive",
        ),
        (
            {"supervisor": {"estimator": "classifier", "judge": "action"}},
            "supervisor: judge: the classifier estimate cannot judge actions",
        ),
        (
            {"supervisor": {"takeover_margin": 0.9, "release_margin": 0.5}},
            "supervisor: takeover_margin must be below release_margin",
        ),
    ],
)
def test_a_bad_spec_is_refused_naming_the_field_and_stores_nothing(idle, body, detail):
    http = idle.client()
    before = http.get("/jobs").json()["total"]
    answer = http.post("/jobs", json=body)
    assert answer.status_code == 422
    assert answer.headers["content-type"] == PROBLEM
    assert detail in answer.json()["detail"]
    assert http.get("/jobs").json()["total"] == before


def test_simultaneous_identical_submits_with_one_key_make_one_job(idle):
    spec = tiny_spec(seed=7)
    barrier = threading.Barrier(8)
    answers = []

    def submit():
        with idle.client() as http:
            barrier.wait(timeout=30)
            answers.append(http.post("/jobs", json=spec, headers={"Idempotency-Key": "same"}))

    threads = [threading.Thread(target=submit) for _ in range(8)]
    for t in threads:
        t.start()
    for t in threads:
        t.join(timeout=60)
    assert sorted(a.status_code for a in answers) == [200] * 7 + [201]
    assert len({a.json()["id"] for a in answers}) == 1
    store = JobStore(idle.settings.store_path)
    assert sum(j.idempotency_key == "same" for j in store.with_status("queued")) == 1
    store.close()
    # The same key with another spec is a conflict, and names the job it made.
    other = idle.client().post("/jobs", json=tiny_spec(seed=8), headers={"Idempotency-Key": "same"})
    assert other.status_code == 409
    assert answers[0].json()["id"] in other.json()["detail"]


def test_stop_delete_filter_and_pages(idle):
    http = idle.client()
    made = [http.post("/jobs", json=tiny_spec(seed=100 + i)).json()["id"] for i in range(3)]
    assert http.delete(f"/jobs/{made[0]}").status_code == 409  # queued: not deletable
    stopped = http.post(f"/jobs/{made[0]}/stop").json()
    assert stopped["status"] == "stopped" and stopped["finished_at"] is not None
    assert http.post(f"/jobs/{made[0]}/stop").json()["status"] == "stopped"
    listed = http.get("/jobs", params={"status": "stopped"}).json()
    assert [j["id"] for j in listed["items"]] == [made[0]]
    first = http.get("/jobs", params={"limit": 2}).json()
    second = http.get("/jobs", params={"limit": 2, "offset": 2}).json()
    ids = [j["id"] for j in first["items"] + second["items"]]
    assert ids[:2] == made[::-1][:2] and len(set(ids)) == len(ids)
    assert first["total"] == second["total"] >= 3
    assert http.get("/jobs", params={"status": "done"}).status_code == 422
    typo = http.get("/jobs", params={"statuss": "stopped"})
    assert (
        typo.status_code == 422
        and typo.json()["detail"] == "query.statuss: unknown query parameter"
    )
    assert http.get("/jobs", params={"limit": 0}).json()["detail"].startswith("query.limit")
    twice = http.get("/compare/curves.csv", params=[("task", "FetchReach-v4"), ("task", "x")])
    assert twice.status_code == 422
    assert twice.json()["detail"] == "query.task: given more than once; it takes one value"
    no_eval = http.get(f"/jobs/{made[1]}/plot.png")
    assert no_eval.status_code == 409 and "no evaluation yet" in no_eval.json()["detail"]
    assert http.delete(f"/jobs/{made[0]}").status_code == 204
    assert http.get(f"/jobs/{made[0]}").status_code == 404


def test_the_store_is_sqlite_in_wal_mode(idle):
    store = JobStore(idle.settings.store_path)
    assert store.journal_mode() == "wal"
    store.close()
    health = idle.client(token=None).get("/healthz").json()
    assert health["max_jobs"] == 0 and set(health["jobs"]) >= {"queued", "stopped"}
    assert json.loads(idle.client().get("/openapi.json").text)["paths"]["/jobs"]["post"]


def test_a_job_whose_process_is_killed_fails_with_that_reason(tmp_path):
    with ThreadServer(tmp_path / "data", max_jobs=1, poll_seconds=0.2) as server:
        http = server.client()
        job = http.post("/jobs", json=tiny_spec(steps=100_000)).json()
        workers = wait_for("the job process", lambda: http.get("/workers").json()["workers"])
        (job_process,) = [w for w in workers if w["kind"] == "job-process"]
        os.kill(job_process["pid"], signal.SIGKILL)  # as the kernel's OOM killer would
        failed = wait_for(
            "the job to fail",
            lambda: (j := http.get(f"/jobs/{job['id']}").json())["status"] != "running" and j,
        )
        assert (failed["status"], failed["reason"]) == ("failed", "job process killed by SIGKILL")
        assert failed["progress"]["live_workers"] == 0
