"""The job endpoints over HTTP on both backends (embedded; Celery on a real Redis with a real worker process):
status, events, cancel, idempotency, 429 — and SIGKILL recovery of a real server (embedded)."""

from __future__ import annotations

import json
import sys
import time

import httpx
import pytest
from fastapi.testclient import TestClient

from service.settings import Settings
from tests.helpers.celery_workers import CeleryWorker
from tests.helpers.jobs_app import make_app
from tests.helpers.processes import ServiceProcess

KEY = "gsk_jobs-suite-key"


@pytest.fixture(scope="module", params=["embedded", "embedded+keys", pytest.param("celery", marks=pytest.mark.slow),
                                        pytest.param("celery+keys", marks=pytest.mark.slow)])
def client(request, tmp_path_factory):
    """The suite's client on each backend, with API keys off and on (then every request carries the key, and the
    jobs are that key's)."""
    folder = tmp_path_factory.mktemp("jobs-api")
    backend, _, keys = request.param.partition("+")
    settings = Settings(data_dir=folder, workers=1, queue_limit=6)
    headers = {}
    if keys:
        settings = settings.model_copy(update={"api_keys": f"suite:{KEY}"})
        headers = {"Authorization": f"Bearer {KEY}"}
    if backend == "embedded":
        with TestClient(make_app(settings), headers=headers) as c:
            yield c
        return
    url = request.getfixturevalue("redis_server").fresh_url()
    settings = settings.model_copy(update={"queue": "celery", "redis_url": url})
    with CeleryWorker(folder, url), TestClient(make_app(settings), headers=headers) as c:
        yield c


def wait_final(c, job_id, timeout=60.0) -> dict:
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        job = c.get(f"/v1/jobs/{job_id}").json()
        if job["status"] in ("succeeded", "failed", "cancelled"):
            return job
        time.sleep(0.05)
    raise AssertionError(f"job {job_id} did not finish")


def test_submit_poll_and_result(client):
    r = client.post("/v1/test-jobs/count", json={"n": 3})
    assert r.status_code == 202
    body = r.json()
    assert body["status"] == "queued" and r.headers["location"] == body["links"]["self"]
    job = wait_final(client, body["job_id"])
    assert job["status"] == "succeeded" and job["result"]["counted"] == 3
    assert job["progress"] == {"stage": "done", "iteration": 3, "total": 3, "fraction": 1.0}
    listed = client.get("/v1/jobs").json()["jobs"]
    assert listed[0]["job_id"] == body["job_id"] and listed[0]["result"] is None
    assert client.get("/jobs/" + body["job_id"]).json()["status"] == "succeeded"  # unversioned alias


def test_wait_s_long_poll_returns_the_finished_job(client):
    r = client.post("/v1/test-jobs/count?wait_s=30", json={"n": 2})
    assert r.status_code == 200 and r.json()["status"] == "succeeded" and r.json()["result"]["counted"] == 2


def test_events_stream_progress_then_a_final_status(client):
    job_id = client.post("/v1/test-jobs/count", json={"n": 25, "sleep": 0.04}).json()["job_id"]
    events = []
    with client.stream("GET", f"/v1/jobs/{job_id}/events") as r:
        assert r.status_code == 200 and r.headers["content-type"].startswith("text/event-stream")
        name = None
        for line in r.iter_lines():
            if line.startswith("event:"):
                name = line.split(":", 1)[1].strip()
            elif line.startswith("data:"):
                events.append((name, json.loads(line.split(":", 1)[1])))
    kinds = [e for e, _ in events]
    assert kinds[-1] == "status" and kinds.count("status") == 1
    assert events[-1][1]["status"] == "succeeded"
    progress = [d["progress"]["fraction"] for e, d in events if e == "progress"]
    assert len(progress) >= 2 and progress == sorted(progress)
    assert client.get("/v1/jobs/nope/events").status_code == 404


def test_cancel_queued_and_running(client):
    running = client.post("/v1/test-jobs/count", json={"n": 5000, "sleep": 0.01}).json()["job_id"]
    queued = client.post("/v1/test-jobs/count", json={"n": 1}).json()["job_id"]
    deadline = time.monotonic() + 30
    while client.get(f"/v1/jobs/{running}").json()["status"] != "running" and time.monotonic() < deadline:
        time.sleep(0.05)
    r = client.delete(f"/v1/jobs/{queued}")
    assert r.status_code == 200 and r.json()["status"] == "cancelled"
    assert client.delete(f"/v1/jobs/{running}").status_code == 200
    assert wait_final(client, running, timeout=15)["status"] == "cancelled"
    r = client.delete(f"/v1/jobs/{running}")
    assert r.status_code == 409 and r.json()["error"]["code"] == "job_finished"
    assert client.delete("/v1/jobs/nope").json()["error"]["code"] == "job_not_found"


def test_idempotency_key(client):
    h = {"Idempotency-Key": "order-17"}
    a = client.post("/v1/test-jobs/count", json={"n": 2}, headers=h)
    b = client.post("/v1/test-jobs/count", json={"n": 2}, headers=h)
    assert a.json()["job_id"] == b.json()["job_id"] and b.headers["idempotent-replayed"] == "true"
    c = client.post("/v1/test-jobs/count", json={"n": 3}, headers=h)
    assert c.status_code == 409 and c.json()["error"]["code"] == "idempotency_conflict"


def test_queue_full_is_429_with_retry_after(client):
    ids = []
    r = None
    for _ in range(10):
        r = client.post("/v1/test-jobs/count", json={"n": 3000, "sleep": 0.01})
        if r.status_code == 429:
            break
        ids.append(r.json()["job_id"])
    assert r is not None and r.status_code == 429
    assert r.json()["error"]["code"] == "queue_full" and int(r.headers["retry-after"]) >= 1
    for job_id in ids:
        client.delete(f"/v1/jobs/{job_id}")
    for job_id in ids:
        assert wait_final(client, job_id, timeout=20)["status"] == "cancelled"


def test_readyz_reports_the_queue(client):
    r = client.get("/readyz")
    assert r.status_code == 200 and r.json()["checks"]["queue"] is True


@pytest.mark.e2e
def test_sigkill_during_a_job_then_restart_every_job_ends(tmp_path):
    service = ServiceProcess(tmp_path, command=[sys.executable, "-m", "tests.helpers.jobs_app"])
    base = service.start().base_url
    try:
        ids = [httpx.post(f"{base}/v1/test-jobs/count", json={"n": 60, "sleep": 0.05}).json()["job_id"]
               for _ in range(3)]
        deadline = time.monotonic() + 30
        while httpx.get(f"{base}/v1/jobs/{ids[0]}").json()["progress"]["iteration"] < 5:
            assert time.monotonic() < deadline
            time.sleep(0.05)
    finally:
        service.kill()
    service.start()
    try:
        deadline = time.monotonic() + 90
        final = {}
        while len(final) < len(ids) and time.monotonic() < deadline:
            for job_id in ids:
                job = httpx.get(f"{base}/v1/jobs/{job_id}").json()
                if job["status"] in ("succeeded", "failed", "cancelled"):
                    final[job_id] = job
            time.sleep(0.2)
        assert len(final) == len(ids), "some job never finished after the restart"
        for job in final.values():
            assert job["status"] == "succeeded" or (job["status"] == "failed" and job["error"]["message"])
        assert final[ids[0]]["attempts"] == 2  # the interrupted job was re-queued, not lost
    finally:
        service.stop()
