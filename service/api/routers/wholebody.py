"""``POST /v1/wholebody`` (a job) and the scene files of a finished whole-body job: ``scene.glb``, ``avatar.glb``,
``preview.png``."""

from __future__ import annotations

import asyncio
from enum import IntEnum

from fastapi import APIRouter, Depends, Header, Query, Request
from fastapi.responses import Response

from service.api.auth import Caller, authenticate, owner_of
from service.api.deps import get_bundle, get_settings, ready_for_inference
from service.api.errors import error_response
from service.api.routers.jobs import IDEMPOTENCY_KEY, JOB_SUBMIT_RESPONSES, get_jobs, submit_job
from service.jobs.backend import JobBackend, JobRecord
from service.jobs.states import JobStatus
from service.runtime import ModelBundle
from service.schemas.common import ErrorResponse
from service.schemas.jobs import JobAccepted
from service.schemas.wholebody import WholeBodyJobOut, WholeBodyRequest
from service.settings import Settings
from service.usecases import avatar as avatar_use_case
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
    stored = await asyncio.to_thread(use_case.check_submission, req, bundle, limits=mesh_limits(settings),
                                     max_samples=settings.max_wholebody_samples)
    return await submit_job(request, jobs, KIND, stored, idempotency_key=idempotency_key, wait_s=req.wait_s,
                            owner=owner_of(caller))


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


class Influences(IntEnum):
    """Joints per vertex of a skinned body."""

    four = 4
    eight = 8


SAMPLE = Query(0, ge=0, description="Index into `result.samples`.")
INFLUENCES = Query(Influences.eight, description=(
    "Joints per vertex of the skinned body: 8 carries every weight of the stand-in body; 4 (renormalised) for engines "
    "that take no more, e.g. three.js. The error it costs is in the `X-Skinning-*` headers and the file's "
    "`asset.extras`."))
AVATAR_HEADERS = {
    "X-Skinning-Influences": {"description": "Joints per vertex in the file", "schema": {"type": "integer"}},
    "X-Skinning-Vertices-Truncated": {"description": "Vertices that had more non-zero weights than that",
                                      "schema": {"type": "integer"}},
    "X-Skinning-Error-Max-Mm": {"description": "Largest vertex displacement the cut costs in the grasp pose (mm)",
                                "schema": {"type": "number"}},
    "X-Skinning-Error-Mean-Mm": {"description": "Mean vertex displacement the cut costs in the grasp pose (mm)",
                                 "schema": {"type": "number"}},
    "X-Pose-Corrective-Targets": {"description": "Morph targets that carry the asset's pose correctives (0: none)",
                                  "schema": {"type": "integer"}},
}


def _glb(data: bytes, job_id: str, sample: int, stem: str = "", headers: dict | None = None) -> Response:
    return Response(data, media_type="model/gltf-binary",
                    headers={"Content-Disposition": f'inline; filename="{job_id}_{sample}{stem}.glb"',
                             **(headers or {})})


@router.get("/jobs/{job_id}/scene.glb", response_class=Response, tags=["jobs"],
            responses={**SCENE_ERRORS, 200: {"content": {"model/gltf-binary": {}},
                                             "description": "Body, guiding hand, object and receptacle"}},
            operation_id="jobSceneGlb", summary="One sample of a whole-body job as a binary glTF scene")
async def job_scene_glb(job_id: str, sample: int = SAMPLE,
                        rigged: bool = Query(False, description="The body as the skinned, animated rig of "
                                                                "`avatar.glb` (with the guiding hand beside it)."),
                        influences: Influences = INFLUENCES,
                        jobs: JobBackend = Depends(get_jobs), bundle: ModelBundle = Depends(get_bundle),
                        caller: Caller | None = Depends(authenticate)) -> Response:
    found = await asyncio.to_thread(_finished_sample, job_id, sample, jobs, owner_of(caller))
    if isinstance(found, Response):
        return found
    await ready_for_inference(bundle)
    if rigged:
        avatar = await asyncio.to_thread(avatar_use_case.sample_avatar, bundle, *found, influences=int(influences),
                                         guide_hand=True)
        return _glb(avatar.data, job_id, sample, headers=avatar_use_case.report_headers(avatar.report))
    return _glb(await asyncio.to_thread(use_case.sample_glb, bundle, *found), job_id, sample)


@router.get("/jobs/{job_id}/avatar.glb", response_class=Response, tags=["jobs"],
            responses={**SCENE_ERRORS, 200: {"content": {"model/gltf-binary": {}}, "headers": AVATAR_HEADERS,
                                             "description": "The skinned SMPL-X body with its reach clip; object "
                                                            "and receptacle nodes"}},
            operation_id="jobAvatarGlb",
            summary="One sample of a whole-body job as a rigged, animated glTF avatar for game engines")
async def job_avatar_glb(job_id: str, sample: int = SAMPLE, influences: Influences = INFLUENCES,
                         jobs: JobBackend = Depends(get_jobs), bundle: ModelBundle = Depends(get_bundle),
                         caller: Caller | None = Depends(authenticate)) -> Response:
    """The body as a glTF skin: the SMPL-X kinematic tree as joint nodes (named as SMPL-X's joints, rotations =
    the returned pose), rest-pose inverse bind matrices, the asset's weights as `JOINTS_0/1`, `WEIGHTS_0/1`; an
    animation `reach` from a neutral standing pose to the grasp (last frame = the returned pose); the asset's pose
    correctives, if any, as morph targets. glTF y-up, metres; the node `world` turns the request's z-up frame."""
    found = await asyncio.to_thread(_finished_sample, job_id, sample, jobs, owner_of(caller))
    if isinstance(found, Response):
        return found
    await ready_for_inference(bundle)
    avatar = await asyncio.to_thread(avatar_use_case.sample_avatar, bundle, *found, influences=int(influences))
    return _glb(avatar.data, job_id, sample, "_avatar", avatar_use_case.report_headers(avatar.report))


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
    await ready_for_inference(bundle)
    data = await asyncio.to_thread(use_case.sample_png, bundle, *found, size=size)
    return Response(data, media_type="image/png")

