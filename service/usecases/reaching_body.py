"""``POST /v1/reaching-body``: SMPL-X bodies whose wrist reaches a point with the arm along a direction (CReach);
``POST /v1/reaching-body-jobs``: the same as a job (:func:`reaching_body_job`), for more bodies than a synchronous
request takes."""

from __future__ import annotations

import time

import numpy as np

from service.core.bundle import ModelBundle, network_path
from service.core.errors import CoreError, ModelUnavailable
from service.jobs.worker import JobContext, JobFailed
from service.schemas.reaching_body import (
    REACH_HEIGHT_M,
    WORLD_EXTENT_M,
    ReachingBodyOut,
    ReachingBodyRequest,
    ReachingBodyResponse,
)
from service.usecases.common import STORED_MAX_SAMPLES, check_num_samples, job_seed, models_used, request_seed

KIND = "reaching_body"

UNIT_TOLERANCE = 1e-3


def validate(req: ReachingBodyRequest, max_samples: int) -> tuple[np.ndarray, np.ndarray]:
    """The request's target and approach as arrays, after the checks the schema cannot express."""
    check_num_samples(req.num_samples, max_samples)
    target = np.asarray(req.target, dtype=np.float64)
    approach = np.asarray(req.approach_direction, dtype=np.float64)
    if not np.isfinite(target).all():
        raise CoreError("target must be finite", field="target")
    if np.abs(target[:2]).max() > WORLD_EXTENT_M:
        raise CoreError(f"target x and y must lie within ±{WORLD_EXTENT_M:g} m", field="target", code="out_of_bounds")
    lo, hi = REACH_HEIGHT_M
    if not lo <= target[2] <= hi:
        raise CoreError(f"target height {target[2]:.3f} m is outside the reachable {lo}–{hi} m", field="target",
                        code="out_of_reach")
    norm = float(np.linalg.norm(approach)) if np.isfinite(approach).all() else float("nan")
    if not abs(norm - 1.0) <= UNIT_TOLERANCE:
        raise CoreError(f"approach_direction must be a unit vector (norm {norm:.4g})", field="approach_direction")
    if req.betas is not None and not np.isfinite(req.betas).all():
        raise CoreError("betas must be finite", field="betas")
    return target, approach


def reaching_body(req: ReachingBodyRequest, bundle: ModelBundle, *, max_samples: int) -> ReachingBodyResponse:
    """CReach bodies for the target and approach direction, corrected unless the request says not to."""
    from service.core.reach.pipeline import reaching_bodies  # (torch: imported on first use, see service.runtime)

    t0 = time.perf_counter()
    target, approach = validate(req, max_samples)
    seed = request_seed(req.seed)
    res = reaching_bodies(bundle, target[None], approach[None], req.hand, gender=req.gender, betas=req.betas,
                          num_samples=req.num_samples, seed=seed, correct=req.correct)
    errors = res.direction_error_deg
    bodies = []
    for i in range(len(res.wrist_error_m)):
        smplx = {k: v[i].tolist() for k, v in res.params.items()}
        bodies.append(ReachingBodyOut(smplx={**smplx, "gender": res.gender, "body_model": res.body_model},
                                      arm_direction=res.arm_direction[i].tolist(),
                                      direction_error_deg=float(errors[i]),
                                      wrist_error_m=float(res.wrist_error_m[i]),
                                      lowest_vertex_z_m=float(res.lowest_z_m[i]),
                                      plausibility=res.plausibility[i]))
    models = models_used(bundle, networks=("creach",), body_models=(res.body_model,))
    return ReachingBodyResponse(bodies=bodies, seed=seed, models=models,
                                timing_ms={**res.timing_ms, "total": (time.perf_counter() - t0) * 1000.0})


def check_submission(req: ReachingBodyRequest, bundle: ModelBundle, *, max_samples: int) -> None:
    """What a reaching-body job would reject, checked before it is queued (the CReach checkpoint included)."""
    validate(req, max_samples)
    path, _ = network_path("creach", bundle.model_dir, bundle.checkpoint_dir)
    if not path.is_file():
        raise ModelUnavailable(f"no checkpoint for the creach network (looked for {path.name})",
                               details={"network": "creach"})


def reaching_body_job(request: dict, ctx: JobContext) -> dict:
    """The job handler: :func:`reaching_body` on the stored request; without a seed, the job id picks one."""
    req = ReachingBodyRequest.model_validate(request)
    req = req.model_copy(update={"seed": job_seed(req.seed, ctx.job_id)})
    ctx.progress("reaching_body", 0, 1)
    try:
        return reaching_body(req, ctx.bundle, max_samples=STORED_MAX_SAMPLES).model_dump(mode="json")
    except CoreError as exc:
        raise JobFailed(exc.code, exc.message, exc.details or None) from exc
