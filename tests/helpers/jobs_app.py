"""An app with the queue's test job kinds and a route that submits them through the real ``submit_job``.

Run as a server for the fault tests (port and data directory from ``GRASP_PORT`` and ``GRASP_DATA_DIR``, as
:class:`~tests.helpers.processes.ServiceProcess` sets them): ``python -m tests.helpers.jobs_app``.
"""

from __future__ import annotations

from fastapi import APIRouter, Body, Depends, Header, Query, Request

from service.api.app import create_app, job_backend
from service.api.auth import Caller, authenticate, owner_of
from service.api.quotas import within_rate
from service.api.routers.jobs import get_jobs, submit_job
from service.jobs.backend import JobBackend
from service.settings import Settings
from tests.helpers.job_kinds import TEST_KINDS


def test_router() -> APIRouter:
    router = APIRouter(dependencies=[Depends(within_rate)])  # keyed like the service's own routes

    @router.post("/v1/test-jobs/{kind}", status_code=202)
    async def submit(kind: str, request: Request, body: dict = Body(...),
                     idempotency_key: str | None = Header(None), wait_s: float = Query(0.0, ge=0, le=60),
                     jobs: JobBackend = Depends(get_jobs), caller: Caller | None = Depends(authenticate)):
        return await submit_job(request, jobs, kind, body, idempotency_key=idempotency_key, wait_s=wait_s,
                                owner=owner_of(caller))

    return router


def make_app(settings: Settings, **create):
    app = create_app(settings, jobs_backend=job_backend(settings, TEST_KINDS), **create)
    app.include_router(test_router())
    return app


if __name__ == "__main__":
    import uvicorn

    s = Settings(job_heartbeat_timeout_s=5)  # GRASP_* from the environment (GRASP_QUEUE, GRASP_REDIS_URL, ...)
    uvicorn.run(make_app(s), host=s.host, port=s.port, log_level="warning")
