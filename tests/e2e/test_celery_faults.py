"""Faults of the Celery queue, each against real processes: a redis-server (AOF on), two `grasp-service worker`
processes and API replicas. A worker SIGKILLed mid-job (the job runs again on the other worker; attempts bounded),
Redis SIGKILLed and restarted (no job lost), an API replica SIGKILLed (the jobs go on; a submission its replica
never published is published by another), Redis unreachable (503, never a 500, and recovery by itself)."""

from __future__ import annotations

import os
import signal
import sys
import time

import httpx
import pytest

from service.jobs.backend import QueueUnavailable
from service.jobs.celery_backend import CeleryBackend
from service.jobs.redis_store import RedisJobStore
from service.jobs.states import JobStatus
from tests.helpers.celery_workers import CeleryWorker
from tests.helpers.job_kinds import TEST_KINDS
from tests.helpers.processes import ServiceProcess
from tests.helpers.redis_server import RedisServer

pytestmark = pytest.mark.e2e

HEARTBEAT_TIMEOUT_S = 3.0
VISIBILITY_TIMEOUT_S = 6.0
FAST = {"GRASP_JOB_HEARTBEAT_TIMEOUT_S": str(HEARTBEAT_TIMEOUT_S),
        "GRASP_JOB_VISIBILITY_TIMEOUT_S": str(VISIBILITY_TIMEOUT_S)}
LONG = {"n": 40, "sleep": 0.1}  # about 4 s of work


@pytest.fixture(scope="module")
def redis(tmp_path_factory):
    with RedisServer(tmp_path_factory.mktemp("redis-faults")) as server:
        yield server


@pytest.fixture(scope="module")
def workers(redis, tmp_path_factory):
    folder = tmp_path_factory.mktemp("workers")
    pair = [CeleryWorker(folder, redis.url(), env=FAST, name=f"w{i}") for i in (1, 2)]
    for w in pair:
        w.start()
    yield pair
    for w in pair:
        w.stop()


def backend(redis, *, sweep: bool = True, max_attempts: int = 3) -> CeleryBackend:
    b = CeleryBackend(redis.url(), TEST_KINDS, heartbeat_timeout_s=HEARTBEAT_TIMEOUT_S,
                      visibility_timeout_s=VISIBILITY_TIMEOUT_S, max_attempts=max_attempts)
    if sweep:
        b.start()
    return b


def wait(b: CeleryBackend, job_id: str, done, timeout: float = 90.0):
    """The job once ``done(job)``; Redis may be away meanwhile."""
    deadline = time.monotonic() + timeout
    job = None
    while time.monotonic() < deadline:
        try:
            job = b.get(job_id)
            if done(job):
                return job
        except QueueUnavailable:
            pass
        time.sleep(0.1)
    raise AssertionError(f"job {job_id}: {job}")


def final(job) -> bool:
    return job.status.final


def running_at(iteration: int):
    return lambda job: job.status == JobStatus.RUNNING and job.progress.iteration >= iteration


def owner_of(workers: list[CeleryWorker], pid: int) -> CeleryWorker:
    return next(w for w in workers if pid in w.pool_pids())


@pytest.mark.parametrize("sweeping", [False, True], ids=["broker-redelivery", "api-sweeper"])
def test_a_worker_killed_mid_job_the_job_runs_again_on_the_other(redis, workers, sweeping):
    """With no API replica sweeping, Celery's redelivery after the visibility timeout alone recovers the job;
    with one, the replica re-queues it once its heartbeat is silent."""
    b = backend(redis, sweep=sweeping)
    try:
        job, _ = b.submit("count", LONG)
        wait(b, job.job_id, running_at(3))
        _, _, pid = b.store.holder(job.job_id)
        victim = owner_of(workers, pid)
        survivor = next(w for w in workers if w is not victim)
        t = time.monotonic()
        victim.kill()  # SIGKILL to its main process and pool at once: a machine going away
        done = wait(b, job.job_id, final)
        assert done.status == JobStatus.SUCCEEDED and done.attempts == 2 and done.result["attempt"] == 2
        assert done.result["pid"] in survivor.pool_pids()
        assert time.monotonic() - t < VISIBILITY_TIMEOUT_S + 30
        victim.start()
    finally:
        b.stop()


def test_attempts_are_bounded_then_the_job_fails_with_the_reason(redis, workers):
    b = backend(redis, max_attempts=2)
    try:
        job, _ = b.submit("count", {"n": 600, "sleep": 0.1})
        for attempt in (1, 2):
            running = wait(b, job.job_id, lambda j, a=attempt: j.attempts == a and running_at(2)(j))
            _, _, pid = b.store.holder(job.job_id)
            os.kill(pid, signal.SIGKILL)  # the pool process running it; its worker starts another
            assert running.attempts == attempt
        done = wait(b, job.job_id, final)
        assert done.status == JobStatus.FAILED and done.attempts == 2
        assert done.error["code"] == "worker_died" and "gave up after 2 attempts" in done.error["message"]
        ok, _ = b.submit("count", {"n": 2})  # and the queue still serves
        assert wait(b, ok.job_id, final).status == JobStatus.SUCCEEDED
    finally:
        b.stop()


def test_redis_killed_and_restarted_loses_no_job(redis, workers):
    b = backend(redis)
    try:
        first, _ = b.submit("count", {"n": 2}, idempotency_key="before-restart")
        assert wait(b, first.job_id, final).status == JobStatus.SUCCEEDED
        ids = [b.submit("count", {"n": 25, "sleep": 0.1})[0].job_id for _ in range(6)]
        wait(b, ids[0], running_at(3))
        redis.kill()  # SIGKILL: only what the append-only file holds comes back
        time.sleep(2.0)
        redis.start()
        jobs = [wait(b, job_id, final, timeout=120) for job_id in ids]
        assert [j.status for j in jobs] == [JobStatus.SUCCEEDED] * len(ids), [j.error for j in jobs]
        kept = b.get(first.job_id)
        assert kept.status == JobStatus.SUCCEEDED and kept.result["counted"] == 2
        again, created = b.submit("count", {"n": 2}, idempotency_key="before-restart")
        assert not created and again.job_id == first.job_id
        assert b.store.counts()["running"] == 0 and b.store.counts()["queued"] == 0
    finally:
        b.stop()


def replica(folder, redis, name: str) -> ServiceProcess:
    return ServiceProcess(folder / name, command=[sys.executable, "-m", "tests.helpers.jobs_app"],
                          env={"GRASP_QUEUE": "celery", "GRASP_REDIS_URL": redis.url(), **FAST})


def test_an_api_replica_killed_the_jobs_go_on(redis, workers, tmp_path):
    a, b = replica(tmp_path, redis, "a").start(), replica(tmp_path, redis, "b").start()
    try:
        ids = [httpx.post(f"{a.base_url}/v1/test-jobs/count", json={"n": 20, "sleep": 0.1}).json()["job_id"]
               for _ in range(4)]
        a.kill()
        # a submission whose replica died between storing it and publishing its message
        orphan = orphan_submission(redis)
        deadline = time.monotonic() + 90
        jobs = {}
        while len(jobs) < 5 and time.monotonic() < deadline:
            for job_id in [*ids, orphan]:
                job = httpx.get(f"{b.base_url}/v1/jobs/{job_id}").json()
                if job["status"] in ("succeeded", "failed", "cancelled"):
                    jobs[job_id] = job
            time.sleep(0.2)
        assert len(jobs) == 5 and {j["status"] for j in jobs.values()} == {"succeeded"}, jobs
    finally:
        a.kill()
        b.stop()


def orphan_submission(redis) -> str:
    """Store a job as a replica does, then die before publishing: only the outbox knows it needs a message."""
    store = RedisJobStore(redis.url())
    job, _ = store.submit("count", {"n": 2}, max_depth=64, outbox_due_ms=int(1000 * time.time()))
    store.close()
    return job.job_id


def test_redis_unreachable_is_503_never_500_and_the_service_recovers(redis, workers, tmp_path):
    api = replica(tmp_path, redis, "c").start()
    try:
        base = api.base_url
        redis.kill()
        ready = httpx.get(f"{base}/readyz")
        assert ready.status_code == 503 and ready.json()["checks"]["queue"] is False
        submitted = httpx.post(f"{base}/v1/test-jobs/count", json={"n": 1})
        assert submitted.status_code == 503 and submitted.json()["error"]["code"] == "queue_unavailable"
        assert int(submitted.headers["retry-after"]) >= 1
        for path in ("/v1/jobs/abc", "/v1/jobs", "/v1/jobs/abc/events"):
            r = httpx.get(f"{base}{path}")
            assert r.status_code == 503 and r.json()["error"]["code"] == "queue_unavailable", path
        assert httpx.delete(f"{base}/v1/jobs/abc").status_code == 503
        assert httpx.get(f"{base}/metrics").status_code == 200
        assert httpx.get(f"{base}/healthz").status_code == 200
        redis.start()
        deadline = time.monotonic() + 30
        while httpx.get(f"{base}/readyz").status_code != 200:
            assert time.monotonic() < deadline, "not ready again after Redis came back"
            time.sleep(0.2)
        r = httpx.post(f"{base}/v1/test-jobs/count?wait_s=60", json={"n": 2}, timeout=90)
        assert r.status_code == 200 and r.json()["status"] == "succeeded"  # the workers reconnected by themselves
    finally:
        api.stop()
