"""Schemas of the job endpoints."""

from __future__ import annotations

from typing import Any, Literal

from pydantic import BaseModel, Field

from service.schemas.common import ErrorBody

JobStatusName = Literal["queued", "running", "succeeded", "failed", "cancelled"]


class ProgressOut(BaseModel):
    stage: str
    iteration: int
    total: int
    fraction: float = Field(ge=0.0, le=1.0)


class JobLinks(BaseModel):
    self: str
    events: str


class JobAccepted(BaseModel):
    """The answer to a job submission still running after ``wait_s``."""

    job_id: str
    status: JobStatusName
    links: JobLinks


class JobOut(BaseModel):
    job_id: str
    kind: str
    status: JobStatusName
    progress: ProgressOut
    attempts: int = Field(description="Attempts started (a job is retried when its worker dies).")
    created_at: str = Field(description="ISO-8601, UTC.")
    started_at: str | None = None
    finished_at: str | None = None
    result: Any = None
    error: ErrorBody | None = None
    links: JobLinks


class JobList(BaseModel):
    jobs: list[JobOut] = Field(description="Newest first; results left out (fetch a job for its result).")
