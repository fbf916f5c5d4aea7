"""``POST /v1/reaching-field``: where can an arm reach this object from."""

from __future__ import annotations

import time

from service.core.bundle import ModelBundle
from service.core.geometry.mesh import MeshLimits
from service.core.reaching_field import ReachingFieldConfig
from service.core.standing.body_reach import reaching_field_for_body
from service.core.standing.body_size import requested_size
from service.schemas.reaching_field import (
    DirectionSample,
    FieldOut,
    ReachingFieldRequest,
    ReachingFieldResponse,
)
from service.usecases.common import check_num_samples, request_seed
from service.usecases.scene_input import object_from_request, obstacles_from_request, repair_stats


def reaching_field(req: ReachingFieldRequest, bundle: ModelBundle, *, limits: MeshLimits,
                   max_samples: int) -> ReachingFieldResponse:
    """The object's ReachingField among the receptacle and obstacles (with the standing places the request's body can
    use, unless ``body_reach`` is off), and directions sampled from it."""
    t0 = time.perf_counter()
    check_num_samples(req.num_samples, max_samples)
    obj = object_from_request(req.object, limits=limits, cache=bundle.derived)
    t1 = time.perf_counter()
    scene, cache_hit = obstacles_from_request(bundle.scene_cache, req.receptacle, req.obstacles, limits=limits)
    t2 = time.perf_counter()
    config = ReachingFieldConfig(grid=req.grid, grid_size=req.grid_size, checks=req.checks)
    size = requested_size(bundle, req.gender, req.betas, req.body_height_m) if req.body_reach else None
    field = reaching_field_for_body(bundle, obj.mesh.vertices, scene, req.hand, size, config)
    t3 = time.perf_counter()
    idx, seed = field.sample(req.num_samples, request_seed(req.seed))
    samples = [DirectionSample(direction=field.directions[i].tolist(),
                               horizontal_direction=field.horizontal_directions[i].tolist(),
                               probability=float(field.probabilities[i])) for i in idx]
    out_field = None
    if req.return_field:
        out_field = FieldOut(directions=field.directions.tolist(), probabilities=field.probabilities.tolist())
    stats = {**field.stats, "seed": seed, "scene_cache": "hit" if cache_hit else "miss",
             "obstacle_faces": scene.face_count, "meshes": repair_stats(obj, scene, req.receptacle is not None)}
    t4 = time.perf_counter()
    ms = 1000.0
    return ReachingFieldResponse(
        samples=samples, field=out_field, stats=stats,
        timing_ms={"total": (t4 - t0) * ms, "object": (t1 - t0) * ms, "scene": (t2 - t1) * ms,
                   "field": (t3 - t2) * ms, "sampling": (t4 - t3) * ms},
    )
