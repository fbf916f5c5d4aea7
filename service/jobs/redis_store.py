"""Job records in Redis, shared by every API replica and worker: each state change one Lua script
(:mod:`service.jobs.redis_scripts`), every read from the same keys, so no process keeps jobs in its own memory.

A lost connection (Redis down or restarting) surfaces as :class:`QueueUnavailable`, whatever the call.
"""

from __future__ import annotations

import contextlib
import functools
import json
import time
import uuid
from collections.abc import Callable, Iterator
from typing import Any, TypeVar

import redis
from redis.backoff import NoBackoff
from redis.retry import Retry

from service.jobs import redis_scripts as scripts
from service.jobs.backend import (
    IdempotencyConflict,
    JobFinished,
    JobNotFound,
    JobRecord,
    Progress,
    QueueFull,
    QueueUnavailable,
    QuotaExceeded,
)
from service.jobs.states import JobStatus
from service.jobs.store import now_iso, request_hash

PREFIX = "grasp:"
LIST_FIELDS = ("kind", "status", "progress", "error", "attempts", "created_at", "started_at", "finished_at",
               "version", "owner")
CONNECTION_ERRORS = (redis.exceptions.ConnectionError, redis.exceptions.TimeoutError)
T = TypeVar("T")


def _reachable(method: Callable[..., T]) -> Callable[..., T]:
    """Turn a lost connection inside ``method`` into :class:`QueueUnavailable`."""

    @functools.wraps(method)
    def call(self: RedisJobStore, *args: Any, **kwargs: Any) -> T:
        try:
            return method(self, *args, **kwargs)
        except CONNECTION_ERRORS as exc:
            raise QueueUnavailable(f"the job store at {self.where} cannot be reached: {exc}") from exc

    return call


def _text(value: bytes | None) -> str | None:
    return value.decode() if value is not None else None


class RedisJobStore:
    """The job records of one Redis database (``url``), under ``prefix``."""

    def __init__(self, url: str, *, prefix: str = PREFIX, socket_timeout_s: float = 5.0,
                 connect_timeout_s: float = 2.0) -> None:
        # One quick retry covers a pooled connection that a Redis restart closed; no backoff, so an unreachable
        # Redis is reported at once instead of after seconds of retries.
        self.url = url
        self.client = redis.Redis.from_url(url, socket_timeout=socket_timeout_s,
                                           socket_connect_timeout=connect_timeout_s, health_check_interval=30,
                                           retry=Retry(NoBackoff(), 1))
        kwargs = self.client.connection_pool.connection_kwargs
        self.where = f"{kwargs.get('host', '?')}:{kwargs.get('port', '?')}/{kwargs.get('db', 0)}"
        self.prefix = prefix
        self._script = {name: self.client.register_script(getattr(scripts, name))
                        for name in ("SUBMIT", "CLAIM", "PROGRESS", "FINISH", "CANCEL", "RECOVER", "TAKE_OUTBOX",
                                     "ACK_OUTBOX", "PRUNE")}

    def _run(self, name: str, *args: Any) -> Any:
        return self._script[name](args=[self.prefix, *args])

    def _key(self, *parts: str) -> str:
        return self.prefix + ":".join(parts)

    # --- reading -------------------------------------------------------------------------------------------

    def ping(self) -> bool:
        """Whether Redis answers now (never raises)."""
        with contextlib.suppress(*CONNECTION_ERRORS, redis.exceptions.RedisError):
            return bool(self.client.ping())
        return False

    @staticmethod
    def _record(job_id: str, h: dict[bytes, bytes], result: bytes | None) -> JobRecord:
        f = {k.decode(): v.decode() for k, v in h.items()}
        return JobRecord(
            job_id=job_id, kind=f["kind"], status=JobStatus(f["status"]),
            request=json.loads(f["request"]) if "request" in f else {},
            progress=Progress(**json.loads(f["progress"])),
            result=json.loads(result) if result is not None else None,
            error=json.loads(f["error"]) if f.get("error") else None,
            attempts=int(f.get("attempts", 0)), created_at=f["created_at"], started_at=f.get("started_at"),
            finished_at=f.get("finished_at"), version=int(f.get("version", 0)), owner=f.get("owner", ""),
        )

    @_reachable
    def get(self, job_id: str, *, owner: str | None = None, with_request: bool = True) -> JobRecord:
        """The job with its result and (unless ``with_request=False``) its request; with ``owner``, only that
        owner's (else :class:`JobNotFound`)."""
        pipe = self.client.pipeline(transaction=False)
        if with_request:
            pipe.hgetall(self._key("job", job_id))
        else:
            pipe.hmget(self._key("job", job_id), *LIST_FIELDS)
        pipe.get(self._key("result", job_id))
        h, result = pipe.execute()
        if not with_request:
            h = {k.encode(): v for k, v in zip(LIST_FIELDS, h, strict=True) if v is not None}
        if not h or (owner is not None and h.get(b"owner", b"").decode() != owner):
            raise JobNotFound(job_id)
        return self._record(job_id, h, result)

    @_reachable
    def version(self, job_id: str, *, owner: str | None = None) -> tuple[int, JobStatus]:
        """Cheap poll for event streams and long polls: the record's version and status."""
        version, status, job_owner = self.client.hmget(self._key("job", job_id), "version", "status", "owner")
        if status is None or (owner is not None and _text(job_owner) != owner):
            raise JobNotFound(job_id)
        return int(version or 0), JobStatus(status.decode())

    @_reachable
    def list(self, *, status: JobStatus | None = None, limit: int = 50, owner: str | None = None) -> list[JobRecord]:
        """Newest first, without requests and results; with ``owner``, only that owner's jobs."""
        index = self._key("index") if owner is None else self._key("owner", owner)
        out: list[JobRecord] = []
        start, page = 0, limit if status is None else max(limit, 100)
        while len(out) < limit:
            ids = self.client.zrevrange(index, start, start + page - 1)
            if not ids:
                break
            pipe = self.client.pipeline(transaction=False)
            for job_id in ids:
                pipe.hmget(self._key("job", job_id.decode()), *LIST_FIELDS)
            gone = []
            for job_id, values in zip(ids, pipe.execute(), strict=True):
                if values[1] is None:
                    gone.append(job_id)  # expired with its TTL before the sweeper pruned it
                    continue
                if status is not None and values[1].decode() != str(status):
                    continue
                h = {k.encode(): v for k, v in zip(LIST_FIELDS, values, strict=True) if v is not None}
                out.append(self._record(job_id.decode(), h, None))
                if len(out) == limit:
                    break
            if gone:
                self.client.zrem(index, *gone)
            start += page
        return out

    @_reachable
    def counts(self) -> dict[str, int]:
        """Number of jobs in each status (finished ones until they are pruned)."""
        pipe = self.client.pipeline(transaction=False)
        pipe.scard(self._key("queued"))
        pipe.zcard(self._key("running"))
        finals = (JobStatus.SUCCEEDED, JobStatus.FAILED, JobStatus.CANCELLED)
        for s in finals:
            pipe.zcard(self._key("finished", str(s)))
        values = pipe.execute()
        return dict(zip(["queued", "running", *map(str, finals)], values, strict=True))

    @_reachable
    def median_duration(self, kind: str) -> float | None:
        """Median run time of the kind's recently succeeded jobs (seconds), for Retry-After estimates."""
        values = sorted(float(v) for v in self.client.lrange(self._key("durations", kind), 0, 49))
        return values[len(values) // 2] if values else None

    @_reachable
    def holder(self, job_id: str) -> tuple[str, str, int] | None:
        """(worker, host key, pid) of the process running the job, or None when it is not running."""
        status, worker, host, pid = self.client.hmget(self._key("job", job_id), "status", "worker", "worker_host",
                                                      "worker_pid")
        if _text(status) != "running" or worker is None:
            return None
        return worker.decode(), _text(host) or "", int(pid or 0)

    # --- submitting and cancelling -----------------------------------------------------------------------

    @_reachable
    def submit(self, kind: str, request: dict, *, idempotency_key: str | None = None, owner: str | None = None,
               max_depth: int, outbox_due_ms: int, max_attempts: int = 3,
               max_owner_active: int | None = None) -> tuple[JobRecord, bool]:
        """Store a queued job (or return the owner's earlier one for the same Idempotency-Key and request).

        A new job enters the outbox due at ``outbox_due_ms``: its submitter publishes the Celery message and then
        acknowledges with that value (:meth:`ack_outbox`); if the submitter dies first, a sweeper publishes it.
        ``max_attempts`` stays with the job, so every worker and replica bounds its retries alike.
        ``max_owner_active`` caps ``owner``'s queued and running jobs (:class:`QuotaExceeded`), counted in the same
        script as the insert, so the cap holds across replicas."""
        job_id = uuid.uuid4().hex
        answer, value = self._run("SUBMIT", job_id, kind, json.dumps(request), request_hash(kind, request),
                                  idempotency_key or "", owner or "", json.dumps(Progress().as_dict()), now_iso(),
                                  repr(time.time()), max_depth, outbox_due_ms, max_attempts,
                                  max_owner_active if owner is not None and max_owner_active else 0)
        answer, value = answer.decode(), value.decode()
        if answer == "conflict":
            raise IdempotencyConflict(idempotency_key)
        if answer == "quota":
            raise QuotaExceeded(int(value), max_owner_active or 0, 0)
        if answer == "full":
            raise QueueFull(int(value), max_depth, 0)
        return self.get(value), answer == "created"

    @_reachable
    def cancel(self, job_id: str, *, owner: str | None = None, ttl_s: float) -> JobRecord:
        """Queued: cancelled at once. Running: flagged, its worker stops at the next iteration."""
        now = time.time()
        answer = self._run("CANCEL", job_id, owner or "", "0" if owner is None else "1", repr(now), now_iso(),
                           ttl_s).decode()
        if answer == "missing":
            raise JobNotFound(job_id)
        if answer == "final":
            raise JobFinished(job_id)
        return self.get(job_id)

    # --- a worker's side -------------------------------------------------------------------------------------

    @_reachable
    def claim(self, job_id: str, worker: str, host: str, pid: int, *, stale_after_s: float, max_attempts: int,
              ttl_s: float, dead_holder: str | None = None) -> tuple[str, int]:
        """Take the job for ``worker``: ``("claimed", attempt)``, or ``("busy", 0)`` (a live worker has it),
        ``("final", 0)`` (it ended, or its dead worker's attempts were spent), ``("missing", 0)`` (expired).

        A running job is taken over when its holder is silent for ``stale_after_s`` or is ``dead_holder``."""
        answer = self._run("CLAIM", job_id, worker, host, pid, repr(time.time()), now_iso(), stale_after_s,
                           max_attempts, ttl_s, json.dumps(Progress("starting").as_dict()), dead_holder or "")
        return answer[0].decode(), int(answer[1]) if len(answer) > 1 else 0

    @_reachable
    def progress(self, job_id: str, worker: str, progress: Progress | None = None) -> tuple[bool, bool]:
        """Heartbeat (and progress, when given) of a running job: (still this worker's, cancellation asked)."""
        owned, cancel = self._run("PROGRESS", job_id, worker, repr(time.time()),
                                  json.dumps(progress.as_dict()) if progress is not None else "")
        return bool(owned), bool(cancel)

    @_reachable
    def finish(self, job_id: str, worker: str, status: JobStatus, *, result: Any = None, error: dict | None = None,
               progress: Progress, ttl_s: float) -> bool:
        """Store the outcome of ``worker``'s job; False when the job is no longer that worker's."""
        return bool(self._run("FINISH", job_id, worker, str(status), json.dumps(result) if result is not None else "",
                              json.dumps(error) if error is not None else "", json.dumps(progress.as_dict()),
                              repr(time.time()), now_iso(), ttl_s))

    @_reachable
    def touch_worker(self, name: str) -> None:
        """A worker process is alive (its models loaded)."""
        self.client.zadd(self._key("workers"), {name: time.time()})

    @_reachable
    def live_workers(self, within_s: float = 10.0) -> int:
        """Worker processes seen in the last ``within_s`` seconds, on any machine."""
        key = self._key("workers")
        pipe = self.client.pipeline(transaction=False)
        pipe.zremrangebyscore(key, "-inf", time.time() - 3600)
        pipe.zcount(key, time.time() - within_s, "+inf")
        return int(pipe.execute()[1])

    @_reachable
    def worker_names(self, within_s: float = 10.0) -> set[str]:
        """The names of the worker processes seen in the last ``within_s`` seconds."""
        return {n.decode() for n in self.client.zrangebyscore(self._key("workers"), time.time() - within_s, "+inf")}

    # --- sweeping (any API replica) -------------------------------------------------------------------------

    @_reachable
    def recover(self, *, stale_after_s: float, max_attempts: int, ttl_s: float,
                limit: int = 100) -> list[tuple[str, str]]:
        """Running jobs whose worker is silent for ``stale_after_s``: (job id, now cancelled|failed|queued)."""
        now = time.time()
        flat = self._run("RECOVER", repr(now), now_iso(), stale_after_s, max_attempts, ttl_s, limit, int(1000 * now))
        return [(flat[i].decode(), flat[i + 1].decode()) for i in range(0, len(flat), 2)]

    @_reachable
    def take_outbox(self, *, lease_s: float = 30.0, limit: int = 100) -> list[tuple[str, str]]:
        """Jobs due for a Celery message, leased to the caller: (job id, lease) to pass to :meth:`ack_outbox`."""
        flat = self._run("TAKE_OUTBOX", int(1000 * time.time()), int(1000 * lease_s), limit)
        return [(flat[i].decode(), flat[i + 1].decode()) for i in range(0, len(flat), 2)]

    @_reachable
    def ack_outbox(self, job_id: str, lease: str | int) -> None:
        """The job's message is published: out of the outbox, unless it was put back under a new lease since."""
        self._run("ACK_OUTBOX", job_id, lease)

    @_reachable
    def prune(self, ttl_s: float, limit: int = 500) -> int:
        """Delete jobs finished more than ``ttl_s`` seconds ago; returns how many."""
        return int(self._run("PRUNE", repr(time.time() - ttl_s), limit))

    def scan_keys(self) -> Iterator[str]:
        """Every key under the prefix (tests and diagnostics)."""
        for key in self.client.scan_iter(match=self.prefix + "*", count=500):
            yield key.decode()

    def close(self) -> None:
        self.client.close()
