"""``POST /v1/grasp``: MANO grasps of an object with a controllable palm direction (CGrasp + RefineNet + polish);
``POST /v1/grasp-jobs``: the same as a job (:func:`grasp_job`), for more samples than a synchronous request takes."""

from __future__ import annotations

import time

import numpy as np

from service.core.bundle import ModelBundle
from service.core.errors import CoreError
from service.core.geometry import mesh as meshes
from service.core.geometry.mesh import MeshLimits
from service.core.reaching_field import ReachingFieldConfig, compute_reaching_field
from service.jobs.worker import JobContext, JobFailed
from service.schemas.bodies import ManoOut
from service.schemas.grasp import GraspMetricsOut, GraspOut, GraspRequest, GraspResponse
from service.usecases.common import (
    STORED_LIMITS,
    STORED_MAX_SAMPLES,
    check_num_samples,
    job_seed,
    request_seed,
)
from service.usecases.scene_input import object_from_request, obstacles_from_request

KIND = "grasp"


def uniform_directions(n: int, seed: int) -> np.ndarray:
    """``n`` seeded directions uniform on the sphere."""
    d = np.random.default_rng(seed).standard_normal((n, 3))
    return d / np.linalg.norm(d, axis=1, keepdims=True)


def approach(direction: list[float]) -> np.ndarray:
    """The requested approach direction as an array, once it is known finite and non-zero."""
    a = np.asarray(direction, dtype=np.float64)
    if not np.isfinite(a).all() or np.linalg.norm(a) < 1e-9:
        raise CoreError("approach_direction must be a finite, non-zero vector", field="approach_direction",
                        code="invalid_direction")
    return a


def grasp(req: GraspRequest, bundle: ModelBundle, *, limits: MeshLimits, max_samples: int) -> GraspResponse:
    """Grasps along the given approach direction, else directions from the receptacle's ReachingField, else
    uniform ones."""
    t0 = time.perf_counter()
    check_num_samples(req.num_samples, max_samples)
    seed = request_seed(req.seed)
    obj = object_from_request(req.object, limits=limits, cache=bundle.derived)
    pose = None
    if req.object.pose is not None:
        pose = (meshes.validate_rotation(req.object.pose.rotation, field="object.pose.rotation"),
                np.asarray(req.object.pose.translation, dtype=np.float64))
    scene = None
    if req.receptacle is not None:
        scene, _ = obstacles_from_request(bundle.scene_cache, req.receptacle, [], limits=limits)
    t1 = time.perf_counter()
    if req.approach_direction is not None:
        a = approach(req.approach_direction)
        directions, source = np.tile(a / np.linalg.norm(a), (req.num_samples, 1)), "given"
    elif scene is not None:
        field = compute_reaching_field(obj.mesh.vertices, scene, req.hand, ReachingFieldConfig())
        idx, _ = field.sample(req.num_samples, seed)
        directions, source = field.directions[np.asarray(idx)], "reaching_field"
    else:
        directions, source = uniform_directions(req.num_samples, seed), "uniform"
    t2 = time.perf_counter()
    from service.core.grasp import generate_grasps  # (torch: imported on first use, as :mod:`service.runtime` says)

    receptacle_sdf = scene.distance_field if (scene is not None and req.polish) else None
    gs = generate_grasps(bundle, obj.mesh, directions, req.hand, seed=seed, refine=req.refine,
                                  polish=req.polish, network=req.network, receptacle_sdf=receptacle_sdf,
                                  object_pose=pose, depth_along_approach=req.metrics_depth)
    t3 = time.perf_counter()
    grasps = [GraspOut(hand=req.hand, mano=ManoOut(**gs.mano[i]), approach_direction=gs.approach_direction[i].tolist(),
                       palm_direction=gs.palm_direction[i].tolist(),
                       direction_error_deg=float(gs.direction_error_deg[i]),
                       metrics=GraspMetricsOut(**gs.metrics[i])) for i in range(len(gs.mano))]
    ms = 1000.0
    return GraspResponse(
        grasps=grasps, direction_source=source, models=gs.models, sdf=gs.sdf,
        stats={"seed": seed, "object_repairs": obj.repairs.as_dict(), "refined": gs.refined, "polished": gs.polished,
               "object_cache": "hit" if gs.timing_ms.get("object_cache") else "miss"},
        timing_ms={"total": (time.perf_counter() - t0) * ms, "input": (t1 - t0) * ms, "directions": (t2 - t1) * ms,
                   **{k: v for k, v in gs.timing_ms.items() if k not in ("total", "object_cache")},
                   "generate": (t3 - t2) * ms},
    )


def check_submission(req: GraspRequest, bundle: ModelBundle, *, limits: MeshLimits, max_samples: int) -> None:
    """What a grasp job would reject, checked before it is queued: sample count, meshes, the direction."""
    check_num_samples(req.num_samples, max_samples)
    object_from_request(req.object, limits=limits, cache=bundle.derived)
    if req.receptacle is not None:
        obstacles_from_request(bundle.scene_cache, req.receptacle, [], limits=limits)
    if req.approach_direction is not None:
        approach(req.approach_direction)


def grasp_job(request: dict, ctx: JobContext) -> dict:
    """The job handler: :func:`grasp` on the stored request with the worker's bundle; without a seed, the job id
    picks one, so that a retried job repeats its first attempt."""
    req = GraspRequest.model_validate(request)
    req = req.model_copy(update={"seed": job_seed(req.seed, ctx.job_id)})
    ctx.progress("grasp", 0, 1)
    try:
        return grasp(req, ctx.bundle, limits=STORED_LIMITS, max_samples=STORED_MAX_SAMPLES).model_dump(mode="json")
    except CoreError as exc:
        raise JobFailed(exc.code, exc.message, exc.details or None) from exc
