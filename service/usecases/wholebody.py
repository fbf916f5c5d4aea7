"""``POST /v1/wholebody``: the submission check, the job (ReachingField → CGrasp + CReach → optimisation) and the
scene files of a finished job's sample.

The job runs in a worker process with that process's ModelBundle (:func:`wholebody_job`, registered in
:mod:`service.usecases.jobs`): stored request JSON in, JSON result out.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import dataclass

import trimesh

from service.core.bundle import ModelBundle, network_path
from service.core.errors import CoreError, ModelUnavailable
from service.core.export import scene_glb, scene_png
from service.core.geometry.mesh import MeshLimits
from service.core.reaching_field import compute_reaching_field
from service.jobs.worker import JobContext, JobFailed
from service.schemas.wholebody import WholeBodyRequest
from service.usecases.common import STORED_LIMITS, check_num_samples, job_seed, models_used
from service.usecases.scene_input import object_from_request, obstacles_from_request, scene_mesh_from_request

KIND = "wholebody"
STORED = STORED_LIMITS
NETWORKS_USED = ("cgrasp", "refinenet", "creach")


@dataclass
class WholeBodyScene:
    """The meshes of a whole-body request, repaired and posed into the world frame."""

    request: WholeBodyRequest
    object: trimesh.Trimesh
    receptacle: trimesh.Trimesh
    obstacles: list[trimesh.Trimesh]


def check_submission(req: WholeBodyRequest, bundle: ModelBundle, *, limits: MeshLimits, max_samples: int) -> None:
    """Everything that can be known wrong before the job runs: sizes, meshes, reachability, checkpoints."""
    check_num_samples(req.num_samples, max_samples, "whole-body jobs take at most")
    obj = object_from_request(req.object, limits=limits, cache=bundle.derived)
    scene, _ = obstacles_from_request(bundle.scene_cache, req.receptacle, req.obstacles, limits=limits)
    compute_reaching_field(obj.mesh.vertices, scene, req.hand)  # raises Unreachable (422) with the filter
    for name in NETWORKS_USED:
        path, _ = network_path(name, bundle.model_dir, bundle.checkpoint_dir)
        if not path.is_file():
            raise ModelUnavailable(f"no checkpoint for the {name} network (looked for {path.name})",
                                   details={"network": name})


def wholebody_scene(request: dict, limits: MeshLimits = STORED) -> WholeBodyScene:
    """Rebuild the meshes of a stored whole-body request (in the worker, and for its scene files)."""
    req = WholeBodyRequest.model_validate(request)
    obj = object_from_request(req.object, limits=limits)
    receptacle, _ = scene_mesh_from_request(req.receptacle.mesh, field="receptacle.mesh", limits=limits)
    obstacles = [scene_mesh_from_request(m, field=f"obstacles[{i}]", limits=limits)[0]
                 for i, m in enumerate(req.obstacles)]
    return WholeBodyScene(req, obj.mesh, receptacle, obstacles)


def wholebody(request: dict, bundle: ModelBundle, *, job_id: str,
              progress: Callable[[str, int, int], None]) -> dict:
    """A whole-body job's result for its stored request: ReachingField → CGrasp + CReach → optimisation, for each
    sample; ``progress(stage, iteration, total)`` is called as the stages go."""
    from service.core.wholebody.pipeline import synthesize_wholebody

    t0 = time.perf_counter()
    progress("preparing", 0, 1)
    scene = wholebody_scene(request)
    req = scene.request
    seed = job_seed(req.seed, job_id)
    t1 = time.perf_counter()
    result = synthesize_wholebody(
        bundle, scene.object, scene.receptacle, req.hand, num_samples=req.num_samples, seed=seed,
        gender=req.gender, betas=req.betas, profile=req.optimization.profile,
        max_iterations=req.optimization.max_iterations, obstacles=scene.obstacles, progress=progress)
    t2 = time.perf_counter()
    samples = [s.as_dict() for s in result.samples]
    bodies = {s.get(k, {}).get("body_model") for s in samples for k in ("smplx", "mano")} - {None}
    return {"samples": samples, "seed": seed, "profile": result.profile, "iterations": result.iterations,
            "reaching_field": result.reaching_field, "models": models_used(bundle, NETWORKS_USED, bodies),
            "timing_ms": {"total": 1000.0 * (time.perf_counter() - t0), "prepare": 1000.0 * (t1 - t0),
                          "synthesis": 1000.0 * (t2 - t1), **stage_ms(result.timings)}}


def wholebody_job(request: dict, ctx: JobContext) -> dict:
    """The job handler: :func:`wholebody` with the worker's bundle and progress (which raises ``JobCancelled`` once
    the job is cancelled); a :class:`CoreError` fails the job with its code."""
    try:
        return wholebody(request, ctx.bundle, job_id=ctx.job_id, progress=ctx.progress)
    except CoreError as exc:
        raise JobFailed(exc.code, exc.message, exc.details or None) from exc


def stage_ms(timings: dict) -> dict[str, float]:
    """The pipeline's per-stage milliseconds (``grasp_ms`` → ``grasp``), its own total left out."""
    return {k.removesuffix("_ms"): float(v) for k, v in timings.items() if k != "total_ms"}


def sample_meshes(bundle: ModelBundle, request: dict, sample: dict) -> list[tuple[str, trimesh.Trimesh]]:
    """The named world-frame meshes of one sample of a whole-body job: body, guiding hand, object, receptacle."""
    from service.core.wholebody.pipeline import scene_meshes  # the pipeline module, imported on first use

    scene = wholebody_scene(request)
    return scene_meshes(bundle, sample, scene.object, scene.receptacle)


def sample_glb(bundle: ModelBundle, request: dict, sample: dict) -> bytes:
    """One sample of a whole-body job as a binary glTF scene."""
    return scene_glb(sample_meshes(bundle, request, sample))


def sample_png(bundle: ModelBundle, request: dict, sample: dict, *, size: int) -> bytes:
    """One sample of a whole-body job rendered as a PNG, views ``size`` pixels square."""
    return scene_png(sample_meshes(bundle, request, sample), size=size,
                     approach_direction=sample["approach_direction"])
