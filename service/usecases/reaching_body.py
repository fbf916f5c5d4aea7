"""``POST /v1/reaching-body``: SMPL-X bodies whose wrist reaches a point with the arm along a direction (CReach)."""

from __future__ import annotations

import time

import numpy as np

from service.core.bundle import ModelBundle
from service.core.errors import CoreError
from service.core.reach.pipeline import reaching_bodies
from service.schemas.reaching_body import ReachingBodyOut, ReachingBodyRequest, ReachingBodyResponse
from service.usecases.common import check_num_samples, models_used, request_seed

REACH_HEIGHT_M = (0.05, 2.0)
UNIT_TOLERANCE = 1e-3


def validate(req: ReachingBodyRequest, max_samples: int) -> tuple[np.ndarray, np.ndarray]:
    """The request's target and approach as arrays, after the checks the schema cannot express."""
    check_num_samples(req.num_samples, max_samples)
    target = np.asarray(req.target, dtype=np.float64)
    approach = np.asarray(req.approach_direction, dtype=np.float64)
    if not np.isfinite(target).all():
        raise CoreError("target must be finite", field="target")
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
