"""From request JSON to core geometry: decode, validate, repair and pose meshes; reuse cached obstacle scenes."""

from __future__ import annotations

import hashlib
import itertools
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
import trimesh

from service.core.cache import LRUCache
from service.core.geometry import mesh as meshes
from service.core.geometry.mesh import MeshLimits, RepairReport
from service.core.geometry.scene import ObstacleScene
from service.schemas.common import MeshIn, ObjectIn, ReceptacleIn


@dataclass
class PreparedObject:
    mesh: trimesh.Trimesh  # repaired and posed into the world frame
    repairs: RepairReport


def _rows_of_three(rows: list, dtype: type) -> np.ndarray | list:
    """Schema-validated rows as an (N, 3) array, about twice as fast as ``np.asarray`` on nested lists; anything
    else (ragged rows, out-of-range integers) is handed back unchanged for validation to report."""
    if not rows or set(map(len, rows)) != {3}:
        return rows
    try:
        return np.fromiter(itertools.chain.from_iterable(rows), dtype=dtype, count=3 * len(rows)).reshape(-1, 3)
    except (TypeError, ValueError, OverflowError):
        return rows


def mesh_arrays(m: MeshIn, *, field: str, limits: MeshLimits) -> tuple[np.ndarray, np.ndarray]:
    """Validated (V,3) float64 vertices and (F,3) int64 faces of a ``MeshIn``."""
    if m.data is not None:
        return meshes.decode_mesh_bytes(m.data, m.format or "", field=field, limits=limits)
    return meshes.validate_arrays(_rows_of_three(m.vertices, np.float64), _rows_of_three(m.faces, np.int64),
                                  field=field, limits=limits)


def object_from_request(obj: ObjectIn, *, limits: MeshLimits, field: str = "object",
                        cache: LRUCache | None = None,
                        arrays: tuple[np.ndarray, np.ndarray] | None = None) -> PreparedObject:
    """The validated, repaired and posed object mesh (its validated ``arrays`` when known already); with ``cache``,
    the repair of a mesh sent before is reused (validation always runs; a failed repair is never cached). Callers
    must not modify the returned mesh."""
    v, f = arrays if arrays is not None else mesh_arrays(obj.mesh, field=f"{field}.mesh", limits=limits)
    pose = None if obj.pose is None else (obj.pose.rotation, obj.pose.translation)
    return prepared_object(v, f, pose, field=field, cache=cache)


def prepared_object(v: np.ndarray, f: np.ndarray, pose: tuple[object, object] | None, *, field: str = "object",
                    cache: LRUCache | None = None) -> PreparedObject:
    """The object of validated arrays repaired, checked for a plausible scale and posed by ``pose`` (rotation rows,
    translation) into the world frame; ``cache`` as for :func:`object_from_request`."""
    if cache is None:
        mesh, report = meshes.repair(v, f, field=f"{field}.mesh")
    else:
        (mesh, report), _ = cache.get_or_build(f"repaired-mesh:{meshes.content_hash(v, f)}",
                                               lambda: meshes.repair(v, f, field=f"{field}.mesh"))
    meshes.check_scale(mesh, field=f"{field}.mesh", extent_range=meshes.OBJECT_EXTENT_M)
    if pose is not None:
        rotation, translation = pose
        t = np.asarray(translation, dtype=np.float64)
        if not np.isfinite(t).all():
            raise meshes.MeshError(f"{field}.pose.translation must be finite", field=f"{field}.pose.translation",
                                   code="invalid_pose")
        r = meshes.validate_rotation(rotation, field=f"{field}.pose.rotation")
        mesh = meshes.pose_mesh(mesh, r, t)
    return PreparedObject(mesh=mesh, repairs=report)


def scene_mesh_from_request(m: MeshIn, *, field: str, limits: MeshLimits,
                            arrays: tuple[np.ndarray, np.ndarray] | None = None) -> tuple[trimesh.Trimesh,
                                                                                          RepairReport]:
    """A receptacle or obstacle mesh, validated (unless its validated ``arrays`` are given), repaired and checked
    for a plausible scale."""
    v, f = arrays if arrays is not None else mesh_arrays(m, field=field, limits=limits)
    return prepared_scene_mesh(v, f, field=field)


def prepared_scene_mesh(v: np.ndarray, f: np.ndarray, *, field: str) -> tuple[trimesh.Trimesh, RepairReport]:
    """The receptacle or obstacle of validated arrays, repaired and checked for a plausible scale."""
    mesh, report = meshes.repair(v, f, field=field)
    meshes.check_scale(mesh, field=field, extent_range=meshes.SCENE_EXTENT_M)
    return mesh, report


@dataclass
class SceneMesh:
    """A receptacle or obstacle mesh as sent, with its content key and, when it came inline, its validated arrays."""

    field: str
    mesh: MeshIn
    key: str
    arrays: tuple[np.ndarray, np.ndarray] | None


def scene_meshes(receptacle: ReceptacleIn | None, obstacles: Sequence[MeshIn], *,
                 limits: MeshLimits) -> list[SceneMesh]:
    """The receptacle's and obstacles' meshes keyed by content: inline ones validated into arrays, encoded files
    keyed by their bytes (so that a cache hit skips decoding them)."""
    named: list[tuple[str, MeshIn]] = []
    if receptacle is not None:
        named.append(("receptacle.mesh", receptacle.mesh))
    named += [(f"obstacles[{i}]", m) for i, m in enumerate(obstacles)]
    out = []
    for name, m in named:
        if m.data is not None:
            digest = hashlib.blake2b(f"{m.format}:".encode() + m.data.encode(), digest_size=16).hexdigest()
            out.append(SceneMesh(name, m, f"file:{digest}", None))
        else:
            arrays = mesh_arrays(m, field=name, limits=limits)
            out.append(SceneMesh(name, m, f"arrays:{meshes.content_hash(*arrays)}", arrays))
    return out


def obstacles_from_request(cache: LRUCache, receptacle: ReceptacleIn | None, obstacles: Sequence[MeshIn], *,
                           limits: MeshLimits) -> tuple[ObstacleScene, bool]:
    """The obstacle scene of receptacle + obstacles, from the cache when the same meshes were sent before."""
    return obstacle_scene_of(cache, scene_meshes(receptacle, obstacles, limits=limits), limits=limits)


def scene_key(keyed: Sequence[SceneMesh]) -> str:
    """The content key of :func:`scene_meshes`' meshes together (the obstacle scene's cache key)."""
    return hashlib.blake2b("|".join(f"{m.field}={m.key}" for m in keyed).encode(), digest_size=16).hexdigest()


def obstacle_scene_of(cache: LRUCache, keyed: Sequence[SceneMesh], *,
                      limits: MeshLimits) -> tuple[ObstacleScene, bool]:
    """The obstacle scene of :func:`scene_meshes`' meshes, from the cache when the same meshes were sent before."""
    key = scene_key(keyed)

    def build() -> ObstacleScene:
        prepared = [scene_mesh_from_request(m.mesh, field=m.field, limits=limits, arrays=m.arrays) for m in keyed]
        return ObstacleScene.from_meshes([p[0] for p in prepared], [p[1] for p in prepared], key=key)

    return cache.get_or_build(key, build)


def repair_stats(obj: PreparedObject, scene: ObstacleScene, receptacle_given: bool) -> dict:
    """Per-mesh repair reports for the response ``stats``."""
    out: dict = {"object": obj.repairs.as_dict()}
    reports = list(scene.repairs)
    if receptacle_given and reports:
        out["receptacle"] = reports.pop(0).as_dict()
    out["obstacles"] = [r.as_dict() for r in reports]
    return out
