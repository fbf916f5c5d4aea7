"""The job queue on both backends (embedded, and Celery on a real Redis with a real worker process): states,
progress, cancellation, idempotency, limits, retries; and the embedded backend's recovery and retention."""

from __future__ import annotations

import dataclasses
import time
from datetime import datetime

import pytest

from service.jobs.backend import IdempotencyConflict, JobFinished, JobNotFound, QueueFull
from service.jobs.celery_backend import CeleryBackend
from service.jobs.embedded import EmbeddedBackend
from service.jobs.states import JobStatus, can_move
from service.jobs.store import JobStore
from service.runtime import bundle_loader
from tests.helpers.celery_workers import CeleryWorker
from tests.helpers.job_kinds import TEST_KINDS

MODELS = bundle_loader("cpu", None, 32)  # what a worker's handlers get as ctx.bundle
BACKENDS = ["embedded", pytest.param("celery", marks=pytest.mark.slow)]


def wait_for(backend, job_id, statuses, timeout=60.0):
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        job = backend.get(job_id)
        if job.status in statuses:
            return job
        time.sleep(0.05)
    raise AssertionError(f"job {job_id} still {backend.get(job_id).status} after {timeout} s")


FINAL = {JobStatus.SUCCEEDED, JobStatus.FAILED, JobStatus.CANCELLED}


@pytest.fixture(scope="module", params=BACKENDS)
def backend(request, tmp_path_factory):
    """A backend with one worker process: the embedded one's own, or a `grasp-service worker` on Celery."""
    folder = tmp_path_factory.mktemp("jobs")
    if request.param == "embedded":
        b = EmbeddedBackend(folder, TEST_KINDS, bundle_factory=MODELS, workers=1, heartbeat_timeout_s=30)
        b.start()
        yield b
        b.stop()
        return
    url = request.getfixturevalue("redis_server").fresh_url()
    with CeleryWorker(folder, url):
        b = CeleryBackend(url, TEST_KINDS, heartbeat_timeout_s=30)
        b.start()
        yield b
        b.stop()


@pytest.fixture(params=BACKENDS)
def idle_backend(request, tmp_path):
    """A backend nobody runs jobs from (queue limit 2), to see queued jobs stay queued."""
    if request.param == "embedded":
        b = EmbeddedBackend(tmp_path, TEST_KINDS, bundle_factory=MODELS, workers=0, queue_limit=2)
    else:
        b = CeleryBackend(request.getfixturevalue("redis_server").fresh_url(), TEST_KINDS, queue_limit=2)
    b.start()
    yield b
    b.stop()


def test_state_machine():
    assert can_move(JobStatus.QUEUED, JobStatus.RUNNING)
    assert can_move(JobStatus.RUNNING, JobStatus.QUEUED)  # a retry
    assert not can_move(JobStatus.SUCCEEDED, JobStatus.RUNNING)
    assert not can_move(JobStatus.CANCELLED, JobStatus.QUEUED)
    assert all(s.final for s in FINAL) and not JobStatus.RUNNING.final


def test_a_job_runs_to_success_with_progress_and_timestamps(backend):
    job, created = backend.submit("count", {"n": 5})
    assert created and job.status == JobStatus.QUEUED and job.created_at.endswith("Z")
    done = wait_for(backend, job.job_id, FINAL)
    assert done.status == JobStatus.SUCCEEDED, done.error
    assert done.result["counted"] == 5 and done.result["attempt"] == 1
    assert done.result["bundle"] == "ModelBundle"  # the worker loaded the models once, at start
    assert done.progress.fraction == 1.0 and done.progress.stage == "done"
    created_at, started, finished = (datetime.fromisoformat(t.replace("Z", "+00:00"))
                                     for t in (done.created_at, done.started_at, done.finished_at))
    assert created_at <= started <= finished


def test_handler_errors_fail_the_job_with_a_reason(backend):
    job, _ = backend.submit("fail", {})
    done = wait_for(backend, job.job_id, FINAL)
    assert done.status == JobStatus.FAILED
    assert done.error["code"] == "internal_error" and "always fails" in done.error["message"]


def test_cancel_while_running_stops_at_the_next_iteration(backend):
    job, _ = backend.submit("count", {"n": 2000, "sleep": 0.01})
    wait_for(backend, job.job_id, {JobStatus.RUNNING})
    while backend.get(job.job_id).progress.iteration < 3:
        time.sleep(0.02)
    backend.cancel(job.job_id)
    done = wait_for(backend, job.job_id, FINAL, timeout=10)
    assert done.status == JobStatus.CANCELLED
    assert done.progress.iteration < 2000
    with pytest.raises(JobFinished):
        backend.cancel(job.job_id)


def test_unknown_job(backend):
    with pytest.raises(JobNotFound):
        backend.get("no-such-job")
    with pytest.raises(JobNotFound):
        backend.cancel("no-such-job")


@pytest.mark.slow
def test_worker_death_is_retried_and_then_fails_with_a_reason(backend):
    job, _ = backend.submit("crash_once", {})
    done = wait_for(backend, job.job_id, FINAL)
    assert done.status == JobStatus.SUCCEEDED and done.result["attempt"] == 2
    job, _ = backend.submit("crash", {})
    done = wait_for(backend, job.job_id, FINAL, timeout=90)
    assert done.status == JobStatus.FAILED and done.attempts == 3
    assert done.error["code"] == "worker_died"
    ok, _ = backend.submit("count", {"n": 2})  # and the queue still serves
    assert wait_for(backend, ok.job_id, FINAL).status == JobStatus.SUCCEEDED


def test_queued_jobs_cancel_at_once_and_limits_and_idempotency(idle_backend):
    b = idle_backend
    a, created = b.submit("count", {"n": 1}, idempotency_key="k1")
    again, created_again = b.submit("count", {"n": 1}, idempotency_key="k1")
    assert created and not created_again and again.job_id == a.job_id
    with pytest.raises(IdempotencyConflict):
        b.submit("count", {"n": 2}, idempotency_key="k1")
    c, _ = b.submit("count", {"n": 3})
    with pytest.raises(QueueFull) as full:
        b.submit("count", {"n": 4})
    assert full.value.retry_after_s >= 1 and full.value.limit == 2
    cancelled = b.cancel(a.job_id)
    assert cancelled.status == JobStatus.CANCELLED and cancelled.finished_at
    e, _ = b.submit("count", {"n": 5})  # a cancelled job frees its place
    assert b.get(e.job_id).request == {"n": 5}
    assert b.get(e.job_id, with_request=False) == dataclasses.replace(b.get(e.job_id), request={})
    assert [j.job_id for j in b.list()] == [e.job_id, c.job_id, a.job_id]  # newest first
    assert all(j.request == {} for j in b.list())  # lists leave the (possibly large) requests unread
    assert [j.job_id for j in b.list(status=JobStatus.QUEUED)] == [e.job_id, c.job_id]
    assert [j.job_id for j in b.list(limit=1)] == [e.job_id]
    with pytest.raises(ValueError):
        b.submit("no-such-kind", {})


@pytest.mark.slow
def test_restart_recovers_jobs_left_running_by_a_dead_service(tmp_path):
    store = JobStore(tmp_path / "jobs.sqlite3")
    job, _ = store.submit("count", {"n": 3})
    store.claim("somehost-that-died:999999:abc", ["count"])  # a worker on a host that no longer heartbeats
    with store._tx() as db:
        db.execute("UPDATE jobs SET heartbeat = 0 WHERE job_id = ?", (job.job_id,))
    dead_local, _ = store.submit("count", {"n": 2})
    import socket

    store.claim(f"{socket.gethostname()}:999999:abc", ["count"])  # a local pid that is not alive
    assert store.get(job.job_id).status == JobStatus.RUNNING
    b = EmbeddedBackend(tmp_path, TEST_KINDS, bundle_factory=MODELS, workers=1)
    b.start()
    try:
        for j in (job, dead_local):
            done = wait_for(b, j.job_id, FINAL)
            assert done.status == JobStatus.SUCCEEDED and done.attempts == 2
    finally:
        b.stop()


def test_finished_jobs_expire_after_their_ttl(tmp_path):
    store = JobStore(tmp_path / "jobs.sqlite3")
    job, _ = store.submit("count", {"n": 1})
    store.cancel(job.job_id)
    assert store.expire(3600) == 0
    time.sleep(0.05)
    assert store.expire(0.01) == 1
    with pytest.raises(JobNotFound):
        store.get(job.job_id)


def test_an_idle_workers_poll_never_waits_for_a_writer(tmp_path):
    """With nothing queued, claim() is a read: it answers at once while another connection holds the write lock
    (a writer's claim would wait for it, up to the busy timeout); with a job queued it claims it."""
    import sqlite3

    store = JobStore(tmp_path / "jobs.sqlite3")
    writer = sqlite3.connect(tmp_path / "jobs.sqlite3", isolation_level=None)
    writer.execute("BEGIN IMMEDIATE")
    t0 = time.monotonic()
    assert store.claim("w1") is None
    assert time.monotonic() - t0 < 1.0
    writer.execute("ROLLBACK")
    job, _ = store.submit("echo", {"x": 1})
    claimed = store.claim("w1")
    assert claimed is not None and claimed.job_id == job.job_id and claimed.status is JobStatus.RUNNING
    assert store.claim("w1") is None
    writer.close()


def test_progress_between_writes_reads_the_store_for_a_cancellation_only_now_and_then():
    from service.jobs.worker import JobCancelled, JobContext

    class Store:  # counts the reads and writes a context makes
        def __init__(self) -> None:
            self.writes = self.reads = 0
            self.cancelled = False

        def progress(self, job_id, progress, worker) -> bool:
            self.writes += 1
            return self.cancelled

        def cancel_requested(self, job_id) -> bool:
            self.reads += 1
            return self.cancelled

    store = Store()
    ctx = JobContext("j", "count", 1, None, store, "w", min_interval_s=10.0, cancel_check_s=0.05)
    t0 = time.monotonic()
    for i in range(20000):  # an optimiser's iterations, far faster than the checks
        ctx.progress("optimisation", i, 10**9)
    elapsed = time.monotonic() - t0
    assert store.writes == 1 and store.reads <= elapsed / 0.05 + 1
    store.cancelled = True
    t0 = time.monotonic()
    with pytest.raises(JobCancelled):
        while time.monotonic() - t0 < 1.0:
            ctx.progress("optimisation", 1, 10**9)
    assert time.monotonic() - t0 < 0.5
