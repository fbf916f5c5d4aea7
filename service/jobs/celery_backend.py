"""The distributed job backend (``GRASP_QUEUE=celery``): records in Redis, jobs run by Celery workers anywhere.

Every API replica is stateless towards jobs: it stores a submission in Redis (queue limit, Idempotency-Key and the
record in one script), publishes the job's Celery message, and reads jobs back from Redis. A sweeper thread in each
replica publishes messages whose submitter died before it could (the outbox), takes jobs back from workers that
went silent (re-queued, or failed with the reason once their attempts are spent) and deletes finished jobs at
their TTL; replicas sweep side by side, each step a script, so any number of them may run or die.
"""

from __future__ import annotations

import contextlib
import logging
import math
import threading
import time
from collections.abc import Collection

from service.jobs.backend import JobRecord, QueueFull, QueueUnavailable, QuotaExceeded
from service.jobs.celery_app import celery_app, publish
from service.jobs.redis_store import RedisJobStore
from service.jobs.states import JobStatus

log = logging.getLogger("service.jobs")


class CeleryBackend:
    """Jobs on Celery + Redis (``redis_url``), the kinds in ``job_kinds`` accepted."""

    def __init__(self, redis_url: str, job_kinds: Collection[str], *, queue_limit: int = 64, max_attempts: int = 3,
                 result_ttl_s: float = 86400.0, heartbeat_timeout_s: float = 30.0, visibility_timeout_s: float = 300.0,
                 sweep_every_s: float = 1.0, publish_grace_s: float = 5.0, owner_limit: int | None = None) -> None:
        self.redis_url = redis_url
        self.store = RedisJobStore(redis_url)
        self.app = celery_app(redis_url, visibility_timeout_s=visibility_timeout_s)
        self.job_kinds = frozenset(job_kinds)
        self.queue_limit = queue_limit
        self.max_attempts = max_attempts
        self.result_ttl_s = result_ttl_s
        self.heartbeat_timeout_s = heartbeat_timeout_s
        self.sweep_every_s = sweep_every_s
        self.publish_grace_s = publish_grace_s
        self.owner_limit = owner_limit
        self._halt = threading.Event()
        self._sweeper: threading.Thread | None = None

    # --- lifecycle -----------------------------------------------------------------------------------------

    def start(self) -> None:
        """Start sweeping (Redis may still be away: the service starts, and is ready once it answers)."""
        self._sweeper = threading.Thread(target=self._sweep_loop, name="job-sweeper", daemon=True)
        self._sweeper.start()

    def stop(self, timeout_s: float = 10.0) -> None:
        self._halt.set()
        if self._sweeper is not None:
            self._sweeper.join(timeout=timeout_s)
        self.store.close()
        self.app.close()

    def _sweep_loop(self) -> None:
        last_prune = 0.0
        unreachable = False
        while not self._halt.wait(self.sweep_every_s):
            try:
                self.sweep(prune=time.monotonic() - last_prune > 60.0)
                if time.monotonic() - last_prune > 60.0:
                    last_prune = time.monotonic()
                if unreachable:
                    log.info("job store reachable again")
                unreachable = False
            except QueueUnavailable as exc:
                if not unreachable:
                    log.warning("job sweeper: %s", exc)
                unreachable = True
            except Exception:  # the sweeper must outlive anything Redis or the broker answers
                log.exception("job sweeper pass failed")

    def sweep(self, *, prune: bool = False) -> None:
        """One pass: silent workers' jobs taken back, due messages published, expired jobs deleted."""
        for job_id, status in self.store.recover(stale_after_s=self.heartbeat_timeout_s,
                                                 max_attempts=self.max_attempts, ttl_s=self.result_ttl_s):
            log.warning("job %s: its worker went silent; now %s", job_id, status)
        for job_id, lease in self.store.take_outbox(lease_s=max(30.0, 3 * self.publish_grace_s)):
            if self._publish(job_id):
                self.store.ack_outbox(job_id, lease)
        if prune:
            self.store.prune(self.result_ttl_s)

    def _publish(self, job_id: str) -> bool:
        try:
            publish(self.app, job_id)
            return True
        except Exception as exc:  # kombu's errors when the broker is away: the outbox keeps the job
            log.warning("job %s: message not published yet (%s)", job_id, exc)
            return False

    # --- the JobBackend interface --------------------------------------------------------------------------

    def submit(self, kind: str, request: dict, *, idempotency_key: str | None = None,
               owner: str | None = None) -> tuple[JobRecord, bool]:
        if kind not in self.job_kinds:
            raise ValueError(f"no handler for job kind {kind!r}")
        due = int(1000 * (time.time() + self.publish_grace_s))
        try:
            job, created = self.store.submit(kind, request, idempotency_key=idempotency_key, owner=owner,
                                             max_depth=self.queue_limit, outbox_due_ms=due,
                                             max_attempts=self.max_attempts, max_owner_active=self.owner_limit)
        except (QueueFull, QuotaExceeded) as over:
            ahead = over.depth if isinstance(over, QueueFull) else 1  # a key's own next job frees a place
            over.retry_after_s = self._retry_after(kind, ahead)
            raise
        if created and self._publish(job.job_id):
            with contextlib.suppress(QueueUnavailable):  # left in the outbox, a sweeper acknowledges it later
                self.store.ack_outbox(job.job_id, due)
        return job, created

    def _retry_after(self, kind: str, depth: int) -> int:
        with contextlib.suppress(QueueUnavailable):
            per_job = self.store.median_duration(kind) or 5.0
            workers = max(1, self.store.live_workers())
            return max(1, math.ceil(per_job * depth / workers))
        return 5

    def get(self, job_id: str, *, owner: str | None = None, with_request: bool = True) -> JobRecord:
        return self.store.get(job_id, owner=owner, with_request=with_request)

    def version(self, job_id: str, *, owner: str | None = None) -> tuple[int, JobStatus]:
        return self.store.version(job_id, owner=owner)

    def list(self, *, status: JobStatus | None = None, limit: int = 50,
             owner: str | None = None) -> list[JobRecord]:
        return self.store.list(status=status, limit=limit, owner=owner)

    def cancel(self, job_id: str, *, owner: str | None = None) -> JobRecord:
        return self.store.cancel(job_id, owner=owner, ttl_s=self.result_ttl_s)

    def ready(self) -> bool:
        return self.store.ping()

    def counts(self) -> dict[str, int]:
        """Jobs by status for the metrics; empty while Redis is away."""
        with contextlib.suppress(QueueUnavailable):
            return self.store.counts()
        return {}

    def live_workers(self) -> int:
        """Worker processes that beat in the last seconds, on every machine (0 while Redis is away)."""
        with contextlib.suppress(QueueUnavailable):
            return self.store.live_workers()
        return 0
