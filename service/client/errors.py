"""The client's errors: the service's error envelope as an exception, and a job that did not end well."""

from __future__ import annotations

from typing import Any


class GraspServiceError(Exception):
    """A non-2xx answer: its status and the envelope's ``code``, ``message`` and ``details``."""

    def __init__(self, status: int, code: str, message: str, details: Any = None,
                 headers: dict[str, str] | None = None) -> None:
        super().__init__(f"{status} {code}: {message}")
        self.status, self.code, self.message, self.details = status, code, message, details
        self.headers = headers or {}


class JobNotSucceeded(Exception):
    """A waited-for job ended ``failed`` or ``cancelled``; ``job`` is its final record."""

    def __init__(self, job: Any) -> None:
        err = f": {job.error.code}: {job.error.message}" if getattr(job, "error", None) else ""
        super().__init__(f"job {job.job_id} {job.status}{err}")
        self.job = job


class JobTimeout(TimeoutError):
    """A job was still running when the wait ran out (it was cancelled if the call asked for that)."""

    def __init__(self, job_id: str, timeout_s: float, cancelled: bool) -> None:
        super().__init__(f"job {job_id} did not finish in {timeout_s:.0f} s" + ("; cancelled" if cancelled else ""))
        self.job_id, self.timeout_s, self.cancelled = job_id, timeout_s, cancelled
