"""``POST /v1/wholebody`` (a job) and the scene files of a finished whole-body job: ``scene.glb``, ``preview.png``."""

from __future__ import annotations

import asyncio

from fastapi import APIRouter, Depends, Header, Query, Request
from fastapi.responses import Response

from service.api.deps import get_bundle, get_mesh_limits, get_settings
from service.api.errors import error_response
from service.api.routers.jobs import get_jobs, submit_job
from service.core.bundle import ModelBundle, network_path
from service.core.errors import CoreError, ModelUnavailable
from service.core.export import scene_glb, scene_png
from service.core.geometry.mesh import MeshLimits
from service.core.reaching_field import compute_reaching_field
from service.jobs.backend import JobBackend, JobRecord
from service.jobs.states import JobStatus
from service.schemas.common import ERROR_RESPONSES, ErrorResponse
from service.schemas.jobs import JobAccepted
from service.schemas.wholebody import WholeBodyJobOut, WholeBodyRequest
from service.settings import Settings
from service.usecases.scene_input import object_from_request, obstacles_from_request
from service.usecases.wholebody import NETWORKS_USED, wholebody_scene

router = APIRouter(tags=["whole body"])
KIND = "wholebody"

SUBMIT_RESPONSES = {
    **ERROR_RESPONSES,
    200: {"model": WholeBodyJobOut, "description": "The job finished within `wait_s`"},
    409: {"model": ErrorResponse, "description": "The Idempotency-Key was used with a different request"},
    429: {"model": ErrorResponse, "description": "The queue is full; see `Retry-After`",
          "headers": {"Retry-After": {"description": "Seconds to wait", "schema": {"type": "integer"}}}},
    503: {"model": ErrorResponse, "description": "A network the job needs has no checkpoint here"},
}
SCENE_ERRORS = {
    404: {"model": ErrorResponse, "description": "No such job, or no such sample in its result"},
    409: {"model": ErrorResponse, "description": "The job has not succeeded (yet), or is not a whole-body job"},
}


def check_submission(req: WholeBodyRequest, bundle: ModelBundle, limits: MeshLimits, settings: Settings) -> None:
    """Everything that can be known wrong before the job runs: sizes, meshes, reachability, checkpoints."""
    if req.num_samples > settings.max_wholebody_samples:
        raise CoreError(f"num_samples is {req.num_samples}; whole-body jobs take at most "
                        f"{settings.max_wholebody_samples}", field="num_samples", code="too_many_samples")
    obj = object_from_request(req.object, limits=limits, cache=bundle.derived)
    scene, _ = obstacles_from_request(bundle.scene_cache, req.receptacle, req.obstacles, limits=limits)
    compute_reaching_field(obj.mesh.vertices, scene, req.hand)  # raises Unreachable (422) with the filter
    for name in NETWORKS_USED:
        path, _ = network_path(name, bundle.model_dir, bundle.checkpoint_dir)
        if not path.is_file():
            raise ModelUnavailable(f"no checkpoint for the {name} network (looked for {path.name})",
                                   details={"network": name})


@router.post("/wholebody", status_code=202, response_model=JobAccepted, responses=SUBMIT_RESPONSES,
             summary="Submit a whole-body grasp job (an avatar grasping the object on its receptacle)")
async def submit_wholebody(req: WholeBodyRequest, request: Request,
                           idempotency_key: str | None = Header(
                               None, max_length=200, description="Same key and request: the same job."),
                           bundle: ModelBundle = Depends(get_bundle), limits: MeshLimits = Depends(get_mesh_limits),
                           settings: Settings = Depends(get_settings), jobs: JobBackend = Depends(get_jobs)):
    await asyncio.to_thread(check_submission, req, bundle, limits, settings)
    return await submit_job(request, jobs, KIND, req.job_request(), idempotency_key=idempotency_key,
                            wait_s=req.wait_s)


def _scene_parts(job_id: str, sample: int, jobs: JobBackend, bundle: ModelBundle, *, with_sample: bool = False):
    """The named world-frame meshes of one sample of a succeeded whole-body job (and the sample), or an error
    response."""
    job: JobRecord = jobs.get(job_id)
    if job.kind != KIND:
        return error_response(409, "not_a_scene_job", f"job {job_id} is a {job.kind!r} job; it has no scene")
    if job.status != JobStatus.SUCCEEDED:
        return error_response(409, "job_not_succeeded", f"job {job_id} is {job.status}; scene files exist once it "
                              "has succeeded", {"status": str(job.status)})
    samples = job.result.get("samples", [])
    if sample >= len(samples):
        return error_response(404, "sample_not_found", f"job {job_id} has {len(samples)} samples; there is no "
                              f"sample {sample}", {"samples": len(samples), "sample": sample})
    from service.core.wholebody.pipeline import scene_meshes  # the pipeline module, imported on first use

    scene = wholebody_scene(job.request)
    parts = scene_meshes(bundle, samples[sample], scene.object, scene.receptacle)
    return (parts, samples[sample]) if with_sample else parts


@router.get("/jobs/{job_id}/scene.glb", response_class=Response, tags=["jobs"],
            responses={**SCENE_ERRORS, 200: {"content": {"model/gltf-binary": {}},
                                             "description": "Body, guiding hand, object and receptacle"}},
            summary="One sample of a whole-body job as a binary glTF scene")
async def job_scene_glb(job_id: str, sample: int = Query(0, ge=0, description="Index into `result.samples`."),
                        jobs: JobBackend = Depends(get_jobs), bundle: ModelBundle = Depends(get_bundle)) -> Response:
    parts = await asyncio.to_thread(_scene_parts, job_id, sample, jobs, bundle)
    if isinstance(parts, Response):
        return parts
    data = await asyncio.to_thread(scene_glb, parts)
    return Response(data, media_type="model/gltf-binary",
                    headers={"Content-Disposition": f'inline; filename="{job_id}_{sample}.glb"'})


@router.get("/jobs/{job_id}/preview.png", response_class=Response, tags=["jobs"],
            responses={**SCENE_ERRORS, 200: {"content": {"image/png": {}}, "description": "Rendered views"}},
            summary="One sample of a whole-body job rendered as a PNG: three views from where the person stands and "
                    "two close-ups of the grasp")
async def job_preview_png(job_id: str, sample: int = Query(0, ge=0, description="Index into `result.samples`."),
                          size: int = Query(320, ge=64, le=1024, description="Pixels per view (square)."),
                          jobs: JobBackend = Depends(get_jobs),
                          bundle: ModelBundle = Depends(get_bundle)) -> Response:
    found = await asyncio.to_thread(_scene_parts, job_id, sample, jobs, bundle, with_sample=True)
    if isinstance(found, Response):
        return found
    parts, chosen = found
    data = await asyncio.to_thread(scene_png, parts, size=size, approach_direction=chosen["approach_direction"])
    return Response(data, media_type="image/png")

