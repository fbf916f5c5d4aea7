"""What a whole-body run reads of its scene and assets, built once per mesh or asset and cached on the bundle."""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import TYPE_CHECKING

import numpy as np
import trimesh
from scipy.spatial import ConvexHull

from service.core.bodies.mass import vertex_masses
from service.core.cache import mesh_key, on_disk, once_per
from service.core.geometry.distance_field import FIELD_VERSION, ReceptacleDistanceField
from service.core.geometry.scene import REGION_CELL_M, ObstacleScene, Region
from service.core.geometry.sdf import MeshSDF
from service.core.plausibility import regions_of
from service.core.wholebody.index_sets import BodyIndexSets
from service.core.wholebody.surface import ObjectSurface

if TYPE_CHECKING:
    from service.core.bundle import ModelBundle
    from service.core.grasp.object import GraspObject

OBJECT_GRID_RESOLUTION_M = 0.003
OBJECT_GRID_BAND_M = 0.04


BODY_REACH_M = 3.5  # horizontally from the object: standing places up to 2 m, the translate-back's 1 m, half a body
BODY_FLOOR_M, BODY_TOP_M = -1.0, 3.0  # heights a body's vertices stay between


def obstacle_scene(bundle: ModelBundle, receptacle: trimesh.Trimesh,
                   obstacles: Sequence[trimesh.Trimesh] = ()) -> ObstacleScene:
    """The receptacle and obstacles as one cached :class:`ObstacleScene` (rays, grid SDF), keyed by content; its
    grids go through the bundle's disk cache."""
    meshes = [receptacle, *obstacles]
    key = mesh_key("wholebody", *meshes)
    return bundle.scene_cache.get(key, lambda: ObstacleScene.from_meshes(meshes, key=key, store=bundle.disk_cache))


def body_region(centre: np.ndarray) -> tuple[Region, str]:
    """Where the vertices of a body reaching an object centred at ``centre`` can be, as a box that covers every
    centre of ``centre``'s lattice cell (so that its objects share a grid), and the cell's name."""
    cell = np.round(np.asarray(centre, dtype=np.float64)[:2] / REGION_CELL_M) * REGION_CELL_M + 0.0  # (no -0.0)
    reach = BODY_REACH_M + REGION_CELL_M
    lo = np.array([cell[0] - reach, cell[1] - reach, BODY_FLOOR_M])
    hi = np.array([cell[0] + reach, cell[1] + reach, BODY_TOP_M])
    return (lo, hi), f"{cell[0]:.2f},{cell[1]:.2f}"


def exact_scene_sdf(bundle: ModelBundle, scene: ObstacleScene) -> MeshSDF:
    """Exact signed distance to the obstacle scene, for the reported body–receptacle penetration (built once per
    scene or loaded from the disk cache, and kept with the scene: it goes when the scene leaves the cache)."""

    def build() -> MeshSDF:
        sdf = MeshSDF(scene.mesh.vertices, scene.mesh.faces)
        sdf.drop_mesh_cache()
        return sdf

    return once_per(scene, "exact-sdf", lambda: on_disk(
        bundle.disk_cache, "exact-sdf", f"exact-sdf:v{MeshSDF.VERSION}:{mesh_key('mesh', scene.mesh)}", build,
        MeshSDF.to_arrays, MeshSDF.from_arrays))


def object_grid(bundle: ModelBundle, obj_mesh: trimesh.Trimesh) -> ReceptacleDistanceField:
    """A fine signed-distance grid of the object for the hand-contact stage (differentiable), built once per mesh
    (or loaded from the disk cache)."""
    key = mesh_key("object-grid", obj_mesh)
    return bundle.derived.get(key, lambda: on_disk(
        bundle.disk_cache, "object-grid", f"v{FIELD_VERSION}:{key}:{OBJECT_GRID_RESOLUTION_M}:{OBJECT_GRID_BAND_M}",
        lambda: ReceptacleDistanceField(obj_mesh, resolution=OBJECT_GRID_RESOLUTION_M, band=OBJECT_GRID_BAND_M),
        ReceptacleDistanceField.to_arrays, ReceptacleDistanceField.from_arrays))


def object_surface(bundle: ModelBundle, object_mesh: trimesh.Trimesh) -> ObjectSurface:
    """The object's exact, differentiable near-surface signed distance for the hand-contact stage (built once per mesh;
    each run queries a :meth:`~service.core.wholebody.surface.ObjectSurface.fresh` copy), calibrated to the distances
    the metrics use."""
    from service.core.grasp.object import prepare_object

    gobj, _ = prepare_object(bundle, object_mesh)
    return bundle.derived.get(mesh_key("object-surface", object_mesh), lambda: ObjectSurface(
        gobj.mesh.vertices, gobj.mesh.faces, object_grid(bundle, object_mesh),
        reference=lambda x: gobj.signed_distance(x, max_distance=0.02),
        metric=snap_metric(gobj, object_grid(bundle, object_mesh))))


SNAP_EXACT_M = 0.004  # the snap's distances: the metrics' own within this of the surface (every score threshold)
SNAP_CAP_M = 0.005


def snap_metric(gobj: GraspObject, grid: ReceptacleDistanceField, exact_m: float = SNAP_EXACT_M,
                cap_m: float = SNAP_CAP_M) -> Callable[[np.ndarray], np.ndarray]:
    """The signed distance the contact stage's snap scores with (numpy, m, magnitudes capped at ``cap_m``): the
    metrics' own (exact distance, ray-parity inside test) for points within ``exact_m`` of the surface, where all of
    the snap's score thresholds lie; farther points take the sign of the object's grid ``grid``, since the exact
    inside test is most of the cost and there only tells a capped depth from a capped distance."""

    def fn(x: np.ndarray) -> np.ndarray:
        p = np.asarray(x, dtype=np.float64).reshape(-1, 3)
        d = gobj.unsigned_distance(p, max_distance=cap_m)
        near = d < exact_m
        inside = np.zeros(len(p), dtype=bool)
        if near.any():
            inside[near] = gobj.sdf.contains(p[near])
        if (~near).any():
            inside[~near] = np.asarray(grid.signed_distance(p[~near])).reshape(-1) < 0.0
        return np.where(inside, -d, d)

    return fn


def index_sets(bundle: ModelBundle, body_model: str, side: str) -> BodyIndexSets:
    """The optimiser's vertex sets for a body asset and grasping side (from its annotations)."""

    def build():
        from service.core.grasp.hand import hand_spec

        body = bundle.bodies.get(body_model)
        hand = bundle.bodies.get(hand_model_id(body_model, side))
        ann = bundle.bodies.annotations(body_model)
        sets = BodyIndexSets.from_annotations(ann, side, hand.model.lbs_weights.detach().numpy(),
                                                      body.model.v_template.detach().numpy())
        spec = hand_spec(bundle, body_model.split("-smplx-")[0])
        sets.contact = np.flatnonzero(spec.inner)  # palm side
        sets.palm_pair = spec.palm_pair
        rest = body.model.v_template.detach().double().numpy()
        sets.mass = vertex_masses(rest, body.faces, sets.simplified)
        regions = regions_of(body)
        sets.head = np.flatnonzero(np.isin(sets.simplified, regions.head))
        support = np.concatenate([sets.soles, sets.simplified])
        sets.support_leg = np.where(np.isin(support, regions.legs["left"]), 0,
                                    np.where(np.isin(support, regions.legs["right"]), 1, -1))
        return sets

    return bundle.derived.get(f"wholebody-sets:{body_model}:{side}", build)


def hand_model_id(body_model: str, side: str) -> str:
    """The MANO asset that matches a SMPL-X asset (same provenance)."""
    return f"{body_model.split('-smplx-')[0]}-mano-{side}"


@dataclass
class SceneData:
    """A run's scene: the obstacles (receptacle and others), their distance grid, the object's centre and the
    receptacle's convex hull (for the head-clearance figure)."""

    scene: ObstacleScene
    field: ReceptacleDistanceField | None
    centre: np.ndarray  # object bounding-box centre
    receptacle_hull: np.ndarray  # [K, 3] vertices of the receptacle's convex hull
    receptacle_planes: np.ndarray  # [F, 4] its face planes: unit outward normal n and offset d, n·x + d > 0 outside


def scene_data(bundle: ModelBundle, object_mesh: trimesh.Trimesh, receptacle_mesh: trimesh.Trimesh,
               obstacles: Sequence[trimesh.Trimesh]) -> SceneData:
    """The (cached) scene of an object resting on ``receptacle_mesh`` among ``obstacles``, with the grid of the
    parts a body reaching the object can touch (all parts of furniture-sized scenes)."""
    scene = obstacle_scene(bundle, receptacle_mesh, obstacles)
    obj_v = np.asarray(object_mesh.vertices, dtype=np.float64)
    centre = 0.5 * (obj_v.min(0) + obj_v.max(0))
    region, cell = body_region(centre)
    hull, planes = bundle.derived.get(mesh_key("convex-hull", receptacle_mesh), lambda: convex_hull(receptacle_mesh))
    return SceneData(scene, scene.distance_field_near(region, cell_key=cell), centre, hull, planes)


def convex_hull(mesh: trimesh.Trimesh) -> tuple[np.ndarray, np.ndarray]:
    """The vertices [K, 3] and face planes [F, 4] (outward unit normal, offset) of a mesh's convex hull."""
    hull = ConvexHull(np.asarray(mesh.vertices, dtype=np.float64))
    return hull.points[hull.vertices], hull.equations
