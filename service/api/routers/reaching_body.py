"""``POST /v1/reaching-body``: SMPL-X bodies whose wrist reaches a point with the arm along a direction (CReach);
``POST /v1/reaching-body-jobs``: the same as a job, for more bodies than a synchronous request takes."""

from __future__ import annotations

from fastapi import APIRouter, Depends, Header, Request
from fastapi.responses import Response

from service.api.auth import Caller, authenticate, owner_of
from service.api.deps import get_bundle, get_inference_bundle, get_settings
from service.api.quotas import check_sync_samples
from service.api.routers.jobs import IDEMPOTENCY_KEY, JOB_SUBMIT_RESPONSES, get_jobs, submit_job
from service.jobs.backend import JobBackend
from service.runtime import ModelBundle
from service.schemas.common import ERROR_RESPONSES, ErrorResponse
from service.schemas.jobs import JobAccepted
from service.schemas.reaching_body import (
    ReachingBodyJobOut,
    ReachingBodyJobRequest,
    ReachingBodyRequest,
    ReachingBodyResponse,
)
from service.settings import Settings
from service.usecases import reaching_body as use_case

router = APIRouter(tags=["reaching body"])

JOB_PATH = "/v1/reaching-body-jobs"
RESPONSES = {**ERROR_RESPONSES, 503: {"model": ErrorResponse, "description": "No CReach checkpoint in this deployment"}}


@router.post("/reaching-body", response_model=ReachingBodyResponse, responses=RESPONSES, operation_id="reachingBody",
             summary="Sample SMPL-X bodies reaching a point with a given arm direction")
def reaching_body(req: ReachingBodyRequest, bundle: ModelBundle = Depends(get_inference_bundle),
                  settings: Settings = Depends(get_settings)) -> ReachingBodyResponse:
    check_sync_samples(req.num_samples, settings, JOB_PATH)
    return use_case.reaching_body(req, bundle, max_samples=settings.max_samples)


@router.post("/reaching-body-jobs", status_code=202, response_model=JobAccepted, operation_id="submitReachingBodyJob",
             responses={**JOB_SUBMIT_RESPONSES, 200: {"model": ReachingBodyJobOut,
                                                      "description": "An Idempotency-Key replay of a finished job"}},
             summary="Submit reaching bodies as a job (up to `GRASP_MAX_SAMPLES`); the result is what "
                     "`/v1/reaching-body` answers")
async def submit_reaching_body_job(req: ReachingBodyJobRequest, request: Request,
                                   idempotency_key: str | None = Header(None, **IDEMPOTENCY_KEY),
                                   bundle: ModelBundle = Depends(get_bundle),
                                   settings: Settings = Depends(get_settings), jobs: JobBackend = Depends(get_jobs),
                                   caller: Caller | None = Depends(authenticate)) -> Response:
    use_case.check_submission(req, bundle, max_samples=settings.max_samples)
    return await submit_job(request, jobs, use_case.KIND, req.model_dump(mode="json", exclude_none=True),
                            idempotency_key=idempotency_key, wait_s=0.0, owner=owner_of(caller))
