"""``POST /v1/wholebody``: the submission check, the job (ReachingField → CGrasp + CReach → optimisation) and the
scene files of a finished job's sample.

The job runs in a worker process with that process's ModelBundle (:func:`wholebody_job`, registered in
:mod:`service.usecases.jobs`): stored request JSON in, JSON result out. The request is parsed and validated once, in
the API: what the job stores (:func:`stored_request`) carries its inline meshes as the validated arrays, packed
(:mod:`service.usecases.packed_mesh`), which the worker reads back without a second validation.
"""

from __future__ import annotations

import time
from collections.abc import Callable, MutableMapping, Sequence
from dataclasses import dataclass

import numpy as np
import trimesh

from service.core.bundle import ModelBundle, network_path
from service.core.cache import DiskCache, on_disk
from service.core.errors import CoreError, ModelUnavailable
from service.core.export import scene_glb, scene_png
from service.core.geometry import mesh as meshes
from service.core.geometry.mesh import MeshLimits
from service.core.reaching_field import REACHING_FIELD_VERSION, compute_reaching_field
from service.jobs.worker import JobContext, JobFailed
from service.schemas.common import MeshIn
from service.schemas.wholebody import WholeBodyRequest
from service.usecases.common import STORED_LIMITS, check_num_samples, job_seed, models_used
from service.usecases.packed_mesh import is_packed, pack_mesh, unpack_mesh
from service.usecases.scene_input import (
    SceneMesh,
    mesh_arrays,
    object_from_request,
    obstacle_scene_of,
    prepared_object,
    prepared_scene_mesh,
    scene_key,
    scene_meshes,
)

KIND = "wholebody"
STORED = STORED_LIMITS
NETWORKS_USED = ("cgrasp", "refinenet", "creach")
STORED_FORMAT = 2  # stored_request's layout, its "stored_format" (none: the request as sent, still read)
REACHABLE_KIND = "reachable"  # the disk cache's folder of reachability verdicts
MESHES_APART = {"wait_s": True, "object": {"mesh": True}, "receptacle": True, "obstacles": True}
Arrays = tuple[np.ndarray, np.ndarray]


@dataclass
class WholeBodyScene:
    """A stored whole-body request read back: its meshes repaired and posed into the world frame, and the rest of
    the request (hand, num_samples, seed, gender, betas, optimization) as the API validated it."""

    request: dict
    object: trimesh.Trimesh
    receptacle: trimesh.Trimesh
    obstacles: list[trimesh.Trimesh]


def check_submission(req: WholeBodyRequest, bundle: ModelBundle, *, limits: MeshLimits, max_samples: int) -> dict:
    """Everything that can be known wrong before the job runs (sizes, meshes, reachability, checkpoints); then the
    request as the job stores it (:func:`stored_request`)."""
    check_num_samples(req.num_samples, max_samples, "whole-body jobs take at most")
    object_arrays = None if req.object.mesh.data is not None else mesh_arrays(req.object.mesh, field="object.mesh",
                                                                              limits=limits)
    obj = object_from_request(req.object, limits=limits, cache=bundle.derived, arrays=object_arrays)
    keyed = scene_meshes(req.receptacle, req.obstacles, limits=limits)
    verdict = reachable_key(obj.mesh, keyed, req.hand)
    store = bundle.disk_cache
    if store is None or store.load(REACHABLE_KIND, verdict) is None:
        scene, _ = obstacle_scene_of(bundle.scene_cache, keyed, limits=limits)
        compute_reaching_field(obj.mesh.vertices, scene, req.hand)  # raises Unreachable (422) with the filter
        if store is not None:
            store.store(REACHABLE_KIND, verdict, {"reachable": np.array(True)})
    for name in NETWORKS_USED:
        path, _ = network_path(name, bundle.model_dir, bundle.checkpoint_dir)
        if not path.is_file():
            raise ModelUnavailable(f"no checkpoint for the {name} network (looked for {path.name})",
                                   details={"network": name})
    return stored_request(req, {"object.mesh": object_arrays, **{m.field: m.arrays for m in keyed}})


def reachable_key(object_mesh: trimesh.Trimesh, keyed: Sequence[SceneMesh], hand: str) -> str:
    """The key of a stored verdict that the object (posed) among these scene meshes is reachable with ``hand``: a
    restarted API finds it on disk instead of building the scene's ray structure again to check (the worker still
    computes the reaching field, and fails the job should a scene be unreachable after all)."""
    obj = meshes.content_hash(object_mesh.vertices, object_mesh.faces)
    return f"reachable:v{REACHING_FIELD_VERSION}:{hand}:{obj}:{scene_key(keyed)}"


def stored_request(req: WholeBodyRequest, arrays: dict[str, Arrays | None]) -> dict:
    """What the job stores (and Idempotency-Key compares): the request as validated, defaults filled, without
    ``wait_s``; each inline mesh as its validated ``arrays`` (by field: ``object.mesh``, ``receptacle.mesh``,
    ``obstacles[i]``) packed, encoded files as sent."""
    def stored(m: MeshIn, field: str) -> dict:
        packed = arrays.get(field)
        return pack_mesh(*packed) if packed is not None else m.model_dump(mode="json", exclude_none=True)

    out = req.model_dump(mode="json", exclude=MESHES_APART, exclude_none=True)
    out["object"]["mesh"] = stored(req.object.mesh, "object.mesh")
    out["receptacle"] = {"mesh": stored(req.receptacle.mesh, "receptacle.mesh")}
    out["obstacles"] = [stored(m, f"obstacles[{i}]") for i, m in enumerate(req.obstacles)]
    out["stored_format"] = STORED_FORMAT
    return out


def _as_stored(request: dict, limits: MeshLimits) -> dict:
    """A request stored as sent (format 1: by a service before :func:`stored_request`, or a caller's own dict),
    validated and packed as the API does now."""
    req = WholeBodyRequest.model_validate(request)
    named = [("object.mesh", req.object.mesh), ("receptacle.mesh", req.receptacle.mesh),
             *((f"obstacles[{i}]", m) for i, m in enumerate(req.obstacles))]
    return stored_request(req, {f: None if m.data is not None else mesh_arrays(m, field=f, limits=limits)
                                for f, m in named})


def _arrays(mesh: dict, field: str, limits: MeshLimits) -> Arrays:
    """The arrays of a stored mesh: packed (validated at submission), or an encoded file decoded again."""
    if is_packed(mesh):
        return unpack_mesh(mesh)
    return meshes.decode_mesh_bytes(mesh["data"], mesh["format"], field=field, limits=limits)


REPAIRED_VERSION = 1  # of the stored repaired meshes (:func:`_scene_mesh`): part of their keys


def _scene_mesh(mesh: dict, field: str, limits: MeshLimits, repaired: MutableMapping[str, trimesh.Trimesh] | None,
                store: DiskCache | None = None) -> trimesh.Trimesh:
    """A stored receptacle or obstacle mesh repaired, or as ``repaired`` (by content) or the disk cache ``store``
    kept it."""
    v, f = _arrays(mesh, field, limits)
    key = meshes.content_hash(v, f) if repaired is not None or store is not None else ""
    found = repaired.get(key) if repaired is not None else None
    if found is None:
        found = on_disk(store, "repaired-mesh", f"repaired-mesh:v{REPAIRED_VERSION}:{key}",
                        lambda: prepared_scene_mesh(v, f, field=field)[0],
                        lambda m: {"vertices": np.asarray(m.vertices), "faces": np.asarray(m.faces)},
                        lambda a: trimesh.Trimesh(a["vertices"], a["faces"], process=False))
        if repaired is not None:
            repaired[key] = found
    return found


def wholebody_scene(request: dict, limits: MeshLimits = STORED,
                    repaired: MutableMapping[str, trimesh.Trimesh] | None = None,
                    store: DiskCache | None = None) -> WholeBodyScene:
    """Rebuild the meshes of a stored whole-body request (in the worker, and for its scene files); ``repaired``
    (a bundle's ``scene_meshes``) gives back receptacle meshes repaired before, and keeps the new ones, and so does
    the disk cache ``store`` across processes."""
    if request.get("stored_format") != STORED_FORMAT:
        request = _as_stored(request, limits)
    obj = request["object"]
    pose = (obj["pose"]["rotation"], obj["pose"]["translation"]) if obj.get("pose") else None
    prepared = prepared_object(*_arrays(obj["mesh"], "object.mesh", limits), pose)
    receptacle = _scene_mesh(request["receptacle"]["mesh"], "receptacle.mesh", limits, repaired, store)
    obstacles = [_scene_mesh(m, f"obstacles[{i}]", limits, repaired, store)
                 for i, m in enumerate(request["obstacles"])]
    return WholeBodyScene(request, prepared.mesh, receptacle, obstacles)


def wholebody(request: dict, bundle: ModelBundle, *, job_id: str,
              progress: Callable[[str, int, int], None]) -> dict:
    """A whole-body job's result for its stored request: ReachingField → CGrasp + CReach → optimisation, for each
    sample; ``progress(stage, iteration, total)`` is called as the stages go."""
    from service.core.wholebody.pipeline import synthesize_wholebody

    t0 = time.perf_counter()
    progress("preparing", 0, 1)
    scene = wholebody_scene(request, repaired=bundle.scene_meshes, store=bundle.disk_cache)
    req = scene.request
    seed = job_seed(req.get("seed"), job_id)
    t1 = time.perf_counter()
    result = synthesize_wholebody(
        bundle, scene.object, scene.receptacle, req["hand"], num_samples=req["num_samples"], seed=seed,
        gender=req["gender"], betas=req.get("betas"), profile=req["optimization"]["profile"],
        max_iterations=req["optimization"].get("max_iterations"), obstacles=scene.obstacles, progress=progress)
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
