"""Jobs: status, progress events, cancellation — and ``submit_job``, which job-creating routes share."""

from __future__ import annotations

import asyncio
import json
import time

from fastapi import APIRouter, Depends, Query, Request
from fastapi.responses import JSONResponse
from sse_starlette.sse import EventSourceResponse

from service.jobs.backend import JobBackend, JobRecord, QueueUnavailable
from service.jobs.states import JobStatus
from service.schemas.common import ErrorResponse
from service.schemas.jobs import JobList, JobOut, JobStatusName

router = APIRouter(tags=["jobs"])

EVENT_POLL_S = 0.2
JOB_ERRORS = {404: {"model": ErrorResponse, "description": "No such job (or its retention expired)"}}


def get_jobs(request: Request) -> JobBackend:
    return request.app.state.jobs


def links(request: Request, job_id: str) -> dict:
    base = f"{request.scope.get('root_path', '')}/v1/jobs/{job_id}"
    return {"self": base, "events": f"{base}/events"}


def job_out(request: Request, job: JobRecord, *, include_result: bool = True) -> dict:
    return {**job.as_dict(include_result=include_result), "links": links(request, job.job_id)}


async def submit_job(request: Request, jobs: JobBackend, kind: str, body: dict, *, idempotency_key: str | None,
                     wait_s: float) -> JSONResponse:
    """Queue a job; answer 202 with ``Location``, or 200 with the finished job if it ends within ``wait_s``."""
    job, created = await asyncio.to_thread(jobs.submit, kind, body, idempotency_key=idempotency_key)
    deadline = time.monotonic() + wait_s
    status = job.status
    while not status.final and time.monotonic() < deadline:
        await asyncio.sleep(min(EVENT_POLL_S, max(0.0, deadline - time.monotonic())))
        _, status = await asyncio.to_thread(jobs.version, job.job_id)  # a cheap poll; the record once it ended
    if status.final:
        job = await asyncio.to_thread(jobs.get, job.job_id)
    headers = {"Location": links(request, job.job_id)["self"]}
    if not created:
        headers["Idempotent-Replayed"] = "true"
    if job.status.final:
        return JSONResponse(job_out(request, job), status_code=200, headers=headers)
    return JSONResponse({"job_id": job.job_id, "status": str(status), "links": links(request, job.job_id)},
                        status_code=202, headers=headers)


@router.get("/jobs", response_model=JobList, summary="Recent jobs, newest first")
def list_jobs(request: Request, status: JobStatusName | None = None, limit: int = Query(50, ge=1, le=500),
              jobs: JobBackend = Depends(get_jobs)) -> dict:
    records = jobs.list(status=JobStatus(status) if status else None, limit=limit)
    return {"jobs": [job_out(request, j, include_result=False) for j in records]}


@router.get("/jobs/{job_id}", response_model=JobOut, responses=JOB_ERRORS, summary="A job, with its result")
def get_job(job_id: str, request: Request, jobs: JobBackend = Depends(get_jobs)) -> dict:
    return job_out(request, jobs.get(job_id))


@router.delete("/jobs/{job_id}", response_model=JobOut,
               responses={**JOB_ERRORS, 409: {"model": ErrorResponse, "description": "The job already finished"}},
               summary="Cancel a job: queued at once, running at its next iteration")
def cancel_job(job_id: str, request: Request, jobs: JobBackend = Depends(get_jobs)) -> dict:
    return job_out(request, jobs.cancel(job_id))


@router.get("/jobs/{job_id}/events", responses={**JOB_ERRORS, 200: {"content": {"text/event-stream": {}},
                                                                        "description": "Server-sent events"}},
            response_class=EventSourceResponse,
            summary="Server-sent events: `progress` on every change, then one final `status` event")
async def job_events(job_id: str, jobs: JobBackend = Depends(get_jobs)) -> EventSourceResponse:
    await asyncio.to_thread(jobs.version, job_id)  # answers 404 before the stream starts

    async def stream():
        seen = -1
        while True:
            try:
                version, status = await asyncio.to_thread(jobs.version, job_id)
                job = await asyncio.to_thread(jobs.get, job_id) if version != seen or status.final else None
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
