"""``POST /v1/grasp``: MANO grasps of an object with a controllable palm direction (CGrasp + RefineNet + polish);
``POST /v1/grasp-jobs``: the same as a job, for more grasps than a synchronous request takes."""

from __future__ import annotations

import asyncio

from fastapi import APIRouter, Depends, Header, Request
from fastapi.responses import Response

from service.api.auth import Caller, authenticate, owner_of
from service.api.deps import get_bundle, get_inference_bundle, get_settings
from service.api.quotas import check_sync_samples
from service.api.routers.jobs import IDEMPOTENCY_KEY, JOB_SUBMIT_RESPONSES, get_jobs, submit_job
from service.jobs.backend import JobBackend
from service.runtime import ModelBundle
from service.schemas.common import ERROR_RESPONSES, ErrorResponse
from service.schemas.grasp import GraspJobOut, GraspJobRequest, GraspRequest, GraspResponse
from service.schemas.jobs import JobAccepted
from service.settings import Settings
from service.usecases import grasp as use_case
from service.usecases.common import mesh_limits

router = APIRouter(tags=["grasp"])

JOB_PATH = "/v1/grasp-jobs"
RESPONSES = {**ERROR_RESPONSES, 503: {"model": ErrorResponse, "description": "A network checkpoint is missing"}}


@router.post("/grasp", response_model=GraspResponse, responses=RESPONSES, operation_id="grasp",
             summary="Generate MANO grasps of an object from a requested approach direction")
def grasp(req: GraspRequest, bundle: ModelBundle = Depends(get_inference_bundle),
          settings: Settings = Depends(get_settings)) -> GraspResponse:
    check_sync_samples(req.num_samples, settings, JOB_PATH)
    return use_case.grasp(req, bundle, limits=mesh_limits(settings), max_samples=settings.max_samples)


@router.post("/grasp-jobs", status_code=202, response_model=JobAccepted, operation_id="submitGraspJob",
             responses={**JOB_SUBMIT_RESPONSES, 200: {"model": GraspJobOut,
                                                      "description": "An Idempotency-Key replay of a finished job"}},
             summary="Submit grasps as a job (up to `GRASP_MAX_SAMPLES`); the result is what `/v1/grasp` answers")
async def submit_grasp_job(req: GraspJobRequest, request: Request,
                           idempotency_key: str | None = Header(None, **IDEMPOTENCY_KEY),
                           bundle: ModelBundle = Depends(get_bundle), settings: Settings = Depends(get_settings),
                           jobs: JobBackend = Depends(get_jobs),
                           caller: Caller | None = Depends(authenticate)) -> Response:
    await asyncio.to_thread(use_case.check_submission, req, bundle, limits=mesh_limits(settings),
                            max_samples=settings.max_samples)
    return await submit_job(request, jobs, use_case.KIND, req.model_dump(mode="json", exclude_none=True),
                            idempotency_key=idempotency_key, wait_s=0.0, owner=owner_of(caller))
