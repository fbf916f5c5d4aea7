"""What a job backend offers the API; the embedded (SQLite) and the Celery (Redis) backends implement it."""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any, Protocol

from service.jobs.states import JobStatus


@dataclass
class Progress:
    stage: str = "queued"
    iteration: int = 0
    total: int = 0
    fraction: float = 0.0

    def as_dict(self) -> dict:
        return {"stage": self.stage, "iteration": self.iteration, "total": self.total, "fraction": self.fraction}


@dataclass
class JobRecord:
    """One job as stored: request, state, progress, result or error, timestamps (ISO-8601, UTC)."""

    job_id: str
    kind: str
    status: JobStatus
    request: dict
    progress: Progress = field(default_factory=Progress)
    result: Any = None
    error: dict | None = None
    attempts: int = 0
    created_at: str = ""
    started_at: str | None = None
    finished_at: str | None = None
    version: int = 0  # increases on every change; lets event streams see updates
    owner: str = ""  # the name of the API key that submitted it ('' when keys were off)

    def as_dict(self, *, include_result: bool = True) -> dict:
        out = {"job_id": self.job_id, "kind": self.kind, "status": str(self.status),
               "progress": self.progress.as_dict(), "attempts": self.attempts, "created_at": self.created_at,
               "started_at": self.started_at, "finished_at": self.finished_at, "error": self.error}
        if include_result:
            out["result"] = self.result
        return out


class JobError(Exception):
    """Base of the errors a backend raises for the API to map onto statuses."""


class JobNotFound(JobError):
    pass


class QueueFull(JobError):
    def __init__(self, depth: int, limit: int, retry_after_s: int) -> None:
        super().__init__(f"the queue holds {depth} jobs; the limit is {limit}")
        self.depth, self.limit, self.retry_after_s = depth, limit, retry_after_s


class QueueUnavailable(JobError):
    """The queue's store cannot be reached (Redis down): the API answers 503 ``queue_unavailable``."""

    def __init__(self, message: str, retry_after_s: int = 5) -> None:
        super().__init__(message)
        self.retry_after_s = retry_after_s


class QuotaExceeded(JobError):
    """The submitting key already has its most jobs queued or running."""

    def __init__(self, active: int, limit: int, retry_after_s: int) -> None:
        super().__init__(f"this key has {active} jobs queued or running; the limit is {limit}")
        self.active, self.limit, self.retry_after_s = active, limit, retry_after_s


class IdempotencyConflict(JobError):
    """The Idempotency-Key was used before with a different request."""


class JobFinished(JobError):
    """The job is already in a final state (it cannot be cancelled)."""


class JobBackend(Protocol):
    """The queue interface used by the API.

    ``owner`` is the name of the caller's API key: a job belongs to the key that submitted it, and every call with
    an ``owner`` sees only that owner's jobs (another owner's job is :class:`JobNotFound`, as if it did not exist);
    Idempotency-Keys are unique per owner. ``owner=None`` (keys off) sees every job."""

    def submit(self, kind: str, request: dict, *, idempotency_key: str | None = None,
               owner: str | None = None) -> tuple[JobRecord, bool]:
        """Queue a job; returns it and whether it was created (False: an idempotent resubmission).
        :class:`QueueFull` or :class:`QuotaExceeded` (the owner's cap on queued and running jobs) when over."""

    def get(self, job_id: str, *, owner: str | None = None, with_request: bool = True) -> JobRecord:
        """The job, or :class:`JobNotFound`; ``with_request=False`` leaves its request unread (``{}``), for the
        polls of a job whose request holds meshes."""

    def version(self, job_id: str, *, owner: str | None = None) -> tuple[int, JobStatus]:
        """The job's version and status (a cheap poll), or :class:`JobNotFound`."""

    def list(self, *, status: JobStatus | None = None, limit: int = 50,
             owner: str | None = None) -> list[JobRecord]:
        """Newest first, without their requests (``request`` is ``{}``)."""

    def cancel(self, job_id: str, *, owner: str | None = None) -> JobRecord:
        """Cancel at once when queued, at the next iteration when running; :class:`JobFinished` when final."""

    def ready(self) -> bool:
        """The queue is reachable."""

    def start(self) -> None: ...

    def stop(self) -> None: ...
