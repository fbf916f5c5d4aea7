"""``POST /v1/wholebody`` (a job) and the scene files of a finished whole-body job: ``scene.glb``, ``preview.png``."""

from __future__ import annotations

import asyncio

from fastapi import APIRouter, Depends, Header, Query, Request
from fastapi.responses import Response

from service.api.auth import Caller, authenticate, owner_of
from service.api.deps import get_bundle, get_settings
from service.api.errors import error_response
from service.api.routers.jobs import IDEMPOTENCY_KEY, JOB_SUBMIT_RESPONSES, get_jobs, submit_job
from service.jobs.backend import JobBackend, JobRecord
from service.jobs.states import JobStatus
from service.runtime import ModelBundle
from service.schemas.common import ErrorResponse
from service.schemas.jobs import JobAccepted
from service.schemas.wholebody import WholeBodyJobOut, WholeBodyRequest
from service.settings import Settings
from service.usecases import wholebody as use_case
from service.usecases.common import mesh_limits

router = APIRouter(tags=["whole body"])
KIND = use_case.KIND

SUBMIT_RESPONSES = {**JOB_SUBMIT_RESPONSES,
                    200: {"model": WholeBodyJobOut,
                          "description": "The job finished within `wait_s` (or an Idempotency-Key replay of a "
                                         "finished job)"}}
SCENE_ERRORS = {
    404: {"model": ErrorResponse, "description": "No such job, or no such sample in its result"},
    409: {"model": ErrorResponse, "description": "The job has not succeeded (yet), or is not a whole-body job"},
}


@router.post("/wholebody", status_code=202, response_model=JobAccepted, responses=SUBMIT_RESPONSES,
             operation_id="submitWholebody",
             summary="Submit a whole-body grasp job (an avatar grasping the object on its receptacle)")
async def submit_wholebody(req: WholeBodyRequest, request: Request,
                           idempotency_key: str | None = Header(None, **IDEMPOTENCY_KEY),
                           bundle: ModelBundle = Depends(get_bundle), settings: Settings = Depends(get_settings),
                           jobs: JobBackend = Depends(get_jobs),
                           caller: Caller | None = Depends(authenticate)) -> Response:
    await asyncio.to_thread(use_case.check_submission, req, bundle, limits=mesh_limits(settings),
                            max_samples=settings.max_wholebody_samples)
    return await submit_job(request, jobs, KIND, req.job_request(), idempotency_key=idempotency_key,
                            wait_s=req.wait_s, owner=owner_of(caller))


def _finished_sample(job_id: str, sample: int, jobs: JobBackend, owner: str | None) -> tuple[dict, dict] | Response:
    """The stored request and the chosen sample of a succeeded whole-body job, or an error response."""
    job: JobRecord = jobs.get(job_id, owner=owner)
    if job.kind != KIND:
        return error_response(409, "not_a_scene_job", f"job {job_id} is a {job.kind!r} job; it has no scene")
    if job.status != JobStatus.SUCCEEDED:
        return error_response(409, "job_not_succeeded", f"job {job_id} is {job.status}; scene files exist once it "
                              "has succeeded", {"status": str(job.status)})
    samples = job.result.get("samples", [])
    if sample >= len(samples):
        return error_response(404, "sample_not_found", f"job {job_id} has {len(samples)} samples; there is no "
                              f"sample {sample}", {"samples": len(samples), "sample": sample})
    return job.request, samples[sample]


@router.get("/jobs/{job_id}/scene.glb", response_class=Response, tags=["jobs"],
            responses={**SCENE_ERRORS, 200: {"content": {"model/gltf-binary": {}},
                                             "description": "Body, guiding hand, object and receptacle"}},
            operation_id="jobSceneGlb", summary="One sample of a whole-body job as a binary glTF scene")
async def job_scene_glb(job_id: str, sample: int = Query(0, ge=0, description="Index into `result.samples`."),
                        jobs: JobBackend = Depends(get_jobs), bundle: ModelBundle = Depends(get_bundle),
                        caller: Caller | None = Depends(authenticate)) -> Response:
    found = await asyncio.to_thread(_finished_sample, job_id, sample, jobs, owner_of(caller))
    if isinstance(found, Response):
        return found
    data = await asyncio.to_thread(use_case.sample_glb, bundle, *found)
    return Response(data, media_type="model/gltf-binary",
                    headers={"Content-Disposition": f'inline; filename="{job_id}_{sample}.glb"'})


@router.get("/jobs/{job_id}/preview.png", response_class=Response, tags=["jobs"],
            responses={**SCENE_ERRORS, 200: {"content": {"image/png": {}}, "description": "Rendered views"}},
            summary="One sample of a whole-body job rendered as a PNG: three views from where the person stands and "
                    "two close-ups of the grasp", operation_id="jobPreviewPng")
async def job_preview_png(job_id: str, sample: int = Query(0, ge=0, description="Index into `result.samples`."),
                          size: int = Query(320, ge=64, le=1024, description="Pixels per view (square)."),
                          jobs: JobBackend = Depends(get_jobs), bundle: ModelBundle = Depends(get_bundle),
                          caller: Caller | None = Depends(authenticate)) -> Response:
    found = await asyncio.to_thread(_finished_sample, job_id, sample, jobs, owner_of(caller))
    if isinstance(found, Response):
        return found
    data = await asyncio.to_thread(use_case.sample_png, bundle, *found, size=size)
    return Response(data, media_type="image/png")

