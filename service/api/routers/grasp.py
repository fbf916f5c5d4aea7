"""``POST /v1/grasp``: MANO grasps of an object with a controllable palm direction (CGrasp + RefineNet + polish)."""

from __future__ import annotations

import secrets
import time

import numpy as np
from fastapi import APIRouter, Depends

from service.api.deps import get_bundle, get_mesh_limits, get_settings
from service.core.bundle import ModelBundle
from service.core.errors import CoreError
from service.core.geometry import mesh as meshes
from service.core.geometry.mesh import MeshLimits
from service.core.grasp.pipeline import generate_grasps
from service.core.reaching_field import ReachingFieldConfig, compute_reaching_field
from service.schemas.bodies import ManoOut
from service.schemas.common import ERROR_RESPONSES, ErrorResponse
from service.schemas.grasp import GraspMetricsOut, GraspOut, GraspRequest, GraspResponse
from service.settings import Settings
from service.usecases.scene_input import prepare_object, prepare_obstacles

router = APIRouter(tags=["grasp"])

RESPONSES = {**ERROR_RESPONSES, 503: {"model": ErrorResponse, "description": "A network checkpoint is missing"}}


def uniform_directions(n: int, seed: int) -> np.ndarray:
    """``n`` seeded directions uniform on the sphere."""
    d = np.random.default_rng(seed).standard_normal((n, 3))
    return d / np.linalg.norm(d, axis=1, keepdims=True)


@router.post("/grasp", response_model=GraspResponse, responses=RESPONSES,
             summary="Generate MANO grasps of an object from a requested approach direction")
def grasp(req: GraspRequest, bundle: ModelBundle = Depends(get_bundle), limits: MeshLimits = Depends(get_mesh_limits),
          settings: Settings = Depends(get_settings)) -> GraspResponse:
    t0 = time.perf_counter()
    if req.num_samples > settings.max_samples:
        raise CoreError(f"num_samples is {req.num_samples}; the limit is {settings.max_samples}",
                        field="num_samples", code="too_many_samples")
    seed = req.seed if req.seed is not None else secrets.randbelow(2**31)
    obj = prepare_object(req.object, limits=limits, cache=bundle.derived)
    pose = None
    if req.object.pose is not None:
        pose = (meshes.validate_rotation(req.object.pose.rotation, field="object.pose.rotation"),
                np.asarray(req.object.pose.translation, dtype=np.float64))
    scene = None
    if req.receptacle is not None:
        scene, _ = prepare_obstacles(bundle.scene_cache, req.receptacle, [], limits=limits)
    t1 = time.perf_counter()
    if req.approach_direction is not None:
        a = np.asarray(req.approach_direction, dtype=np.float64)
        if not np.isfinite(a).all() or np.linalg.norm(a) < 1e-9:
            raise CoreError("approach_direction must be a finite, non-zero vector", field="approach_direction",
                            code="invalid_direction")
        directions, source = np.tile(a / np.linalg.norm(a), (req.num_samples, 1)), "given"
    elif scene is not None:
        field = compute_reaching_field(obj.mesh.vertices, scene, req.hand, ReachingFieldConfig())
        idx, _ = field.sample(req.num_samples, seed)
        directions, source = field.directions[np.asarray(idx)], "reaching_field"
    else:
        directions, source = uniform_directions(req.num_samples, seed), "uniform"
    t2 = time.perf_counter()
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
