"""The service's job handlers (registered in :mod:`service.jobs.kinds`): stored request JSON in, JSON result out.

A handler runs in a worker process with that process's ModelBundle; it reports progress through ``ctx.progress``,
which also raises ``JobCancelled`` when the job was cancelled.
"""

from __future__ import annotations

import time
from dataclasses import dataclass

import trimesh

from service.core.geometry.mesh import MeshLimits
from service.schemas.wholebody import WholeBodyRequest
from service.usecases.scene_input import object_from_request, scene_mesh_from_request

# Requests were validated against the service's limits when they were submitted.
STORED = MeshLimits(max_vertices=2**62, max_faces=2**62, max_bytes=2**62)
NETWORKS_USED = ("cgrasp", "refinenet", "creach")


@dataclass
class WholeBodyScene:
    """The meshes of a whole-body request, repaired and posed into the world frame."""

    request: WholeBodyRequest
    object: trimesh.Trimesh
    receptacle: trimesh.Trimesh
    obstacles: list[trimesh.Trimesh]


def wholebody_scene(request: dict, limits: MeshLimits = STORED) -> WholeBodyScene:
    """Rebuild the meshes of a stored whole-body request (in the worker, and for its scene files)."""
    req = WholeBodyRequest.model_validate(request)
    obj = object_from_request(req.object, limits=limits)
    receptacle, _ = scene_mesh_from_request(req.receptacle.mesh, field="receptacle.mesh", limits=limits)
    obstacles = [scene_mesh_from_request(m, field=f"obstacles[{i}]", limits=limits)[0]
                 for i, m in enumerate(req.obstacles)]
    return WholeBodyScene(req, obj.mesh, receptacle, obstacles)


def job_seed(request_seed: int | None, job_id: str) -> int:
    """The request's seed, or one derived from the job id, so a retried job repeats its first attempt."""
    return request_seed if request_seed is not None else int(job_id[:8], 16)


def models_used(bundle, samples: list[dict]) -> list[dict]:
    """The networks and body assets behind a result, with provenance and checksums."""
    bodies = {s.get(k, {}).get("body_model") for s in samples for k in ("smplx", "mano")} - {None}
    out = []
    for a in bundle.describe():
        network = a["kind"] == "network" and a["id"].split("-", 1)[-1] in NETWORKS_USED
        if network or a["id"] in bodies:
            out.append({"id": a["id"], "kind": a["kind"], "provenance": a["provenance"], "sha256": a["sha256"]})
    return out


def wholebody(request: dict, ctx) -> dict:
    """A whole-body grasp job: ReachingField → CGrasp + CReach → optimisation, for each sample."""
    from service.core.wholebody.pipeline import synthesize_wholebody

    t0 = time.perf_counter()
    ctx.progress("preparing", 0, 1)
    scene = wholebody_scene(request)
    req = scene.request
    seed = job_seed(req.seed, ctx.job_id)
    t1 = time.perf_counter()
    result = synthesize_wholebody(
        ctx.bundle, scene.object, scene.receptacle, req.hand, num_samples=req.num_samples, seed=seed,
        gender=req.gender, betas=req.betas, profile=req.optimization.profile,
        max_iterations=req.optimization.max_iterations, obstacles=scene.obstacles, progress=ctx.progress)
    t2 = time.perf_counter()
    samples = [s.as_dict() for s in result.samples]
    return {"samples": samples, "seed": seed, "profile": result.profile, "iterations": result.iterations,
            "reaching_field": result.reaching_field, "models": models_used(ctx.bundle, samples),
            "timing_ms": {"total": 1000.0 * (time.perf_counter() - t0), "prepare": 1000.0 * (t1 - t0),
                          "synthesis": 1000.0 * (t2 - t1), **stage_ms(result.timings)}}


def stage_ms(timings: dict) -> dict[str, float]:
    """The pipeline's per-stage milliseconds (``grasp_ms`` → ``grasp``), its own total left out."""
    return {k.removesuffix("_ms"): float(v) for k, v in timings.items() if k != "total_ms"}
