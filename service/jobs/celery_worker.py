"""Celery workers of the distributed queue: pool processes that load the models once, before their first task, and
the task that runs a job by its id under the record's guard.

The guard (the CLAIM script) lets a delivery run the job only when it is queued, or when the worker that had it is
gone: dead on this host, or silent past the heartbeat timeout. A delivery that finds a live worker on the job (the
broker redelivered a long job's message) sends a fresh message for a later look and is acknowledged, so a job
always has a message until it ends. While a job runs, a thread beats its heartbeat every second and picks up a
cancellation; progress writes do the same, and the handler stops at its next iteration once it is cancelled.
"""

from __future__ import annotations

import logging
import os
import socket
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

from celery import Celery, signals
from celery.exceptions import Reject

from service.heap import freeze_startup_heap
from service.jobs.backend import JobRecord, Progress, QueueUnavailable
from service.jobs.celery_app import QUEUE, RUN_JOB, celery_app, publish
from service.jobs.identity import host_key, pid_alive
from service.jobs.redis_store import RedisJobStore
from service.jobs.states import JobStatus
from service.jobs.worker import Handler, JobContext, Outcome, execute, load_handler, worker_name

log = logging.getLogger("service.jobs")


@dataclass
class WorkerConfig:
    """What every worker process of a deployment agrees on with the API (the same ``GRASP_*`` settings)."""

    redis_url: str
    handler_specs: dict[str, str]
    bundle_factory: Callable[[], Any]
    max_attempts: int = 3  # for jobs stored without their own bound
    result_ttl_s: float = 86400.0
    heartbeat_timeout_s: float = 30.0
    visibility_timeout_s: float = 300.0
    heartbeat_s: float = 1.0
    finish_retry_s: float = 600.0  # how long an outcome waits for Redis to come back before the worker gives up


class JobLease:
    """A running job as its worker sees it: progress and heartbeats to Redis, the cancellation flag back.

    Redis being away does not fail the job: writes are skipped (and logged once) until it answers again."""

    def __init__(self, store: RedisJobStore, job_id: str, worker: str) -> None:
        self.store, self.job_id, self.worker = store, job_id, worker
        self.last = Progress("starting")
        self.cancelled = False
        self.owned = True
        self._unreachable = False

    def _write(self, progress: Progress | None) -> None:
        try:
            self.owned, self.cancelled = self.store.progress(self.job_id, self.worker, progress)
            self._unreachable = False
        except QueueUnavailable as exc:
            if not self._unreachable:
                log.warning("job %s: progress not recorded (%s); the job goes on", self.job_id, exc)
            self._unreachable = True
        if not self.owned:
            log.warning("job %s is no longer %s's; stopping it here", self.job_id, self.worker)

    def progress(self, job_id: str, progress: Progress, worker: str) -> bool:
        """(:class:`~service.jobs.worker.ProgressStore`) record progress; True once the job should stop."""
        self.last = progress
        self._write(progress)
        return self.cancel_requested(job_id)

    def cancel_requested(self, job_id: str) -> bool:
        """Cancelled, or taken over by another worker (as of the last write or heartbeat)."""
        return self.cancelled or not self.owned

    def beat(self) -> None:
        self._write(None)


@dataclass
class WorkerProcess:
    """One pool process: made in the worker's main process, started in each pool process (``start``)."""

    config: WorkerConfig
    store: RedisJobStore | None = None
    bundle: Any = None
    handlers: dict[str, Handler] = field(default_factory=dict)
    name: str = ""
    lease: JobLease | None = None

    def start(self) -> None:
        """Load the handlers and the models (once per process), then beat: alive, and the running job's heartbeat."""
        self.handlers = {kind: load_handler(spec) for kind, spec in self.config.handler_specs.items()}
        self.bundle = self.config.bundle_factory()
        freeze_startup_heap()  # (as the API process does: service.heap)
        self.store = RedisJobStore(self.config.redis_url)
        self.name = worker_name()
        threading.Thread(target=self._beat, name="job-heartbeat", daemon=True).start()
        log.info("worker %s serving %s", self.name, ", ".join(self.handlers) or "nothing")

    def _beat(self) -> None:
        while True:
            lease = self.lease
            try:
                if lease is not None:
                    lease.beat()
                self.store.touch_worker(self.name)
            except Exception:  # the beat must outlive anything Redis answers; the next one tries again
                log.debug("heartbeat failed", exc_info=True)
            time.sleep(self.config.heartbeat_s)

    def _claim(self, job_id: str) -> tuple[str, int]:
        holder = self.store.holder(job_id)
        dead = None
        if holder is not None and holder[1] == host_key() and holder[2] and not pid_alive(holder[2]):
            dead = holder[0]  # its process on this host is gone: no need to wait for the heartbeat to go stale
        return self.store.claim(job_id, self.name, host_key(), os.getpid(),
                                stale_after_s=self.config.heartbeat_timeout_s, max_attempts=self.config.max_attempts,
                                ttl_s=self.config.result_ttl_s, dead_holder=dead)

    def run(self, job_id: str, look_later: Callable[[str, float], None]) -> str:
        """Run the job if the guard lets this delivery; returns the claim's answer."""
        decision, attempt = _retrying(lambda: self._claim(job_id), 30.0, f"job {job_id}: claim")
        if decision == "busy":
            look_later(job_id, self.config.heartbeat_timeout_s)
        if decision != "claimed":
            return decision
        job = _retrying(lambda: self.store.get(job_id), 30.0, f"job {job_id}: record")
        lease = JobLease(self.store, job_id, self.name)
        self.lease = lease
        try:
            outcome = self._execute(job, attempt, lease)
            progress = _final_progress(lease.last, outcome.status)
            stored = _retrying(lambda: self.store.finish(job_id, self.name, outcome.status, result=outcome.result,
                                                         error=outcome.error, progress=progress,
                                                         ttl_s=self.config.result_ttl_s),
                               self.config.finish_retry_s, f"job {job_id}: outcome")
            if not stored:
                log.warning("job %s: outcome dropped, another worker has the job now", job_id)
        finally:
            self.lease = None
        return decision

    def _execute(self, job: JobRecord, attempt: int, lease: JobLease) -> Outcome:
        handler = self.handlers.get(job.kind)
        if handler is None:
            return Outcome(JobStatus.FAILED, error={"code": "no_handler", "message": f"worker {self.name} has no "
                                                    f"handler for job kind {job.kind!r}", "details": None})
        ctx = JobContext(job.job_id, job.kind, attempt, self.bundle, lease, self.name)
        return execute(handler, job, ctx)


def _final_progress(last: Progress, status: JobStatus) -> Progress:
    """The progress a finished job keeps: complete when it succeeded, else where it stopped, named by its status."""
    if status == JobStatus.SUCCEEDED:
        return Progress("done", last.total or 1, last.total or 1, 1.0)
    return Progress(str(status), last.iteration, last.total, last.fraction)


def _retrying(call: Callable[[], Any], within_s: float, what: str) -> Any:
    """``call()``, tried again while Redis is away, for up to ``within_s`` seconds."""
    deadline = time.monotonic() + within_s
    wait = 0.25
    while True:
        try:
            return call()
        except QueueUnavailable as exc:
            if time.monotonic() + wait > deadline:
                raise
            log.warning("%s waits for the job store: %s", what, exc)
            time.sleep(wait)
            wait = min(2 * wait, 5.0)


def worker_app(config: WorkerConfig) -> Celery:
    """The Celery app of a worker: the job task, and the models loaded in each pool process as it starts."""
    app = celery_app(config.redis_url, visibility_timeout_s=config.visibility_timeout_s)
    process = WorkerProcess(config)

    def look_later(job_id: str, after_s: float) -> None:
        try:
            publish(app, job_id, countdown=after_s)
        except Exception as exc:  # kombu's errors when the broker is away
            raise QueueUnavailable(f"cannot publish a later look at job {job_id}: {exc}") from exc

    @app.task(name=RUN_JOB, bind=True, acks_late=True, reject_on_worker_lost=True, ignore_result=True)
    def run_job(task: Any, job_id: str) -> str:
        try:
            return process.run(job_id, look_later)
        except QueueUnavailable as exc:
            # Not acknowledged: back to the queue, or (Redis away) left unacknowledged for redelivery.
            raise Reject(str(exc), requeue=True) from exc

    signals.worker_process_init.connect(lambda **_: process.start(), weak=False)
    return app


def worker_alive_here(redis_url: str, within_s: float = 15.0) -> bool:
    """Whether a pool process of this host (and pid namespace: a container) beat in Redis in the last
    ``within_s`` seconds: a worker container's health check."""
    store = RedisJobStore(redis_url)
    try:
        names = store.worker_names(within_s)
    except QueueUnavailable:
        return False
    finally:
        store.close()
    host = socket.gethostname()
    for name in names:
        name_host, _, rest = name.partition(":")
        pid = rest.partition(":")[0]
        if name_host == host and pid.isdigit() and pid_alive(int(pid)) and int(pid) != os.getpid():
            return True
    return False


def run_celery_worker(config: WorkerConfig, *, concurrency: int = 1, loglevel: str = "info") -> None:
    """Serve the queue with ``concurrency`` pool processes until stopped (SIGTERM: finish running jobs first)."""
    worker_app(config).worker_main([
        "worker", f"--concurrency={max(1, concurrency)}", "--pool=prefork", f"--queues={QUEUE}",
        f"--loglevel={loglevel.upper()}", f"--hostname=grasp-{os.getpid()}@%h", "--without-gossip",
        "--without-mingle", "--without-heartbeat",
    ])
