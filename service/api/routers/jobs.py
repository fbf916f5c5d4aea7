"""Jobs: status, progress events, cancellation — and ``submit_job``, which job-creating routes share."""

from __future__ import annotations

import asyncio
import json
import time

from fastapi import APIRouter, Depends, Query, Request
from fastapi.responses import JSONResponse
from sse_starlette.sse import EventSourceResponse

from service.api.auth import Caller, authenticate, owner_of
from service.jobs.backend import JobBackend, JobRecord, QueueUnavailable
from service.jobs.states import JobStatus
from service.schemas.common import ERROR_RESPONSES, ErrorResponse
from service.schemas.jobs import JobList, JobOut, JobStatusName

router = APIRouter(tags=["jobs"])

EVENT_POLL_S = 0.2
RETRY_AFTER = {"Retry-After": {"description": "Seconds to wait", "schema": {"type": "integer"}, "required": True}}
QUEUE_UNAVAILABLE = "`queue_unavailable`: the distributed queue's Redis cannot be reached; see `Retry-After`"
JOB_ERRORS = {404: {"model": ErrorResponse, "description": "No such job of this key (or its retention expired)"},
              503: {"model": ErrorResponse, "description": QUEUE_UNAVAILABLE}}
JOB_SUBMIT_RESPONSES = {
    **ERROR_RESPONSES,
    409: {"model": ErrorResponse, "description": "The Idempotency-Key was used with a different request"},
    429: {"model": ErrorResponse, "headers": RETRY_AFTER,
          "description": "`queue_full` (the queue), `quota_exceeded` (this key's jobs) or `rate_limited`; see "
                         "`Retry-After`"},
    503: {"model": ErrorResponse, "description": "`model_unavailable` (a network the job needs has no checkpoint "
                                                 f"here), or {QUEUE_UNAVAILABLE}"},
}
IDEMPOTENCY_KEY = {"max_length": 200, "description": "Same key and request: the same job (per API key)."}


def get_jobs(request: Request) -> JobBackend:
    return request.app.state.jobs


def links(request: Request, job_id: str) -> dict:
    base = f"{request.scope.get('root_path', '')}/v1/jobs/{job_id}"
    return {"self": base, "events": f"{base}/events"}


def job_out(request: Request, job: JobRecord, *, include_result: bool = True) -> dict:
    return {**job.as_dict(include_result=include_result), "links": links(request, job.job_id)}


async def submit_job(request: Request, jobs: JobBackend, kind: str, body: dict, *, idempotency_key: str | None,
                     wait_s: float, owner: str | None = None) -> JSONResponse:
    """Queue a job of ``owner``; answer 202 with ``Location``, or 200 with the finished job if it ends within
    ``wait_s``."""
    job, created = await asyncio.to_thread(jobs.submit, kind, body, idempotency_key=idempotency_key, owner=owner)
    deadline = time.monotonic() + wait_s
    status = job.status
    while not status.final and time.monotonic() < deadline:
        await asyncio.sleep(min(EVENT_POLL_S, max(0.0, deadline - time.monotonic())))
        _, status = await asyncio.to_thread(jobs.version, job.job_id, owner=owner)  # a cheap poll
    if status.final:  # the record once it ended
        job = await asyncio.to_thread(jobs.get, job.job_id, owner=owner, with_request=False)
    headers = {"Location": links(request, job.job_id)["self"]}
    if not created:
        headers["Idempotent-Replayed"] = "true"
    if job.status.final:
        return JSONResponse(job_out(request, job), status_code=200, headers=headers)
    return JSONResponse({"job_id": job.job_id, "status": str(status), "links": links(request, job.job_id)},
                        status_code=202, headers=headers)


@router.get("/jobs", response_model=JobList, operation_id="listJobs", responses={503: JOB_ERRORS[503]},
            summary="Recent jobs of the caller's key, newest first")
def list_jobs(request: Request, status: JobStatusName | None = None, limit: int = Query(50, ge=1, le=500),
              jobs: JobBackend = Depends(get_jobs), caller: Caller | None = Depends(authenticate)) -> dict:
    records = jobs.list(status=JobStatus(status) if status else None, limit=limit, owner=owner_of(caller))
    return {"jobs": [job_out(request, j, include_result=False) for j in records]}


@router.get("/jobs/{job_id}", response_model=JobOut, responses=JOB_ERRORS, operation_id="getJob",
            summary="A job, with its result")
def get_job(job_id: str, request: Request, jobs: JobBackend = Depends(get_jobs),
            caller: Caller | None = Depends(authenticate)) -> dict:
    return job_out(request, jobs.get(job_id, owner=owner_of(caller), with_request=False))


@router.delete("/jobs/{job_id}", response_model=JobOut, operation_id="cancelJob",
               responses={**JOB_ERRORS, 409: {"model": ErrorResponse, "description": "The job already finished"}},
               summary="Cancel a job: queued at once, running at its next iteration (it stays readable)")
def cancel_job(job_id: str, request: Request, jobs: JobBackend = Depends(get_jobs),
               caller: Caller | None = Depends(authenticate)) -> dict:
    return job_out(request, jobs.cancel(job_id, owner=owner_of(caller)))


@router.get("/jobs/{job_id}/events", responses={**JOB_ERRORS, 200: {"content": {"text/event-stream": {}},
                                                                        "description": "Server-sent events"}},
            response_class=EventSourceResponse, operation_id="jobEvents",
            summary="Server-sent events: `progress` on every change, then one final `status` event")
async def job_events(job_id: str, jobs: JobBackend = Depends(get_jobs),
                     caller: Caller | None = Depends(authenticate)) -> EventSourceResponse:
    owner = owner_of(caller)
    await asyncio.to_thread(jobs.version, job_id, owner=owner)  # answers 404 before the stream starts

    async def stream():
        seen = -1
        while True:
            try:
                version, status = await asyncio.to_thread(jobs.version, job_id, owner=owner)
                job = (await asyncio.to_thread(jobs.get, job_id, owner=owner, with_request=False)
                       if version != seen or status.final else None)
            except QueueUnavailable:  # Redis restarting: the stream waits for it (pings keep the connection)
                await asyncio.sleep(1.0)
                continue
            if job is None:
                await asyncio.sleep(EVENT_POLL_S)
                continue
            if job.status.final:
                yield {"event": "status", "id": str(job.version),
                       "data": json.dumps({"job_id": job.job_id, "status": str(job.status), "error": job.error,
                                           "progress": job.progress.as_dict(), "finished_at": job.finished_at})}
                return
            if job.version != seen:
                seen = job.version
                yield {"event": "progress", "id": str(job.version),
                       "data": json.dumps({"job_id": job.job_id, "status": str(job.status),
                                           "progress": job.progress.as_dict()})}
            await asyncio.sleep(EVENT_POLL_S)

    return EventSourceResponse(stream(), ping=15)
