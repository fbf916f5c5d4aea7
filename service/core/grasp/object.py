"""The object as the grasp stage sees it, prepared once per mesh (and pose) and cached on the bundle: network-frame
points and their BPS code per hand side, dense surface samples, and exact signed distances for the metrics.

The network frame is centred at the object's bounding-box centre in its world orientation (the object pose's
rotation applied, as CWGrasp passes the object's real rotation); 2048 sampled vertices are BPS-encoded. Reported
signed distances take the sign from :class:`~service.core.geometry.sdf.MeshSDF`'s inside test (ray parity for
watertight meshes, winding numbers otherwise) and the exact distance to the triangles of the nearest samples on the
solid's boundary; the polish's planes come from the same samples, so that both see one solid where parts overlap.
"""

from __future__ import annotations

import hashlib
from typing import TYPE_CHECKING

import numpy as np
import trimesh
from pykdtree.kdtree import KDTree

from service.core import rotations
from service.core.cache import DiskCache, mesh_key, on_disk, once_per
from service.core.geometry.plane_grid import PlaneGrid
from service.core.geometry.sdf import MeshSDF, boundary_sides
from service.core.geometry.triangles import nearest_of_triangles
from service.core.nets import bps as bps_mod
from service.core.parallel import query_chunks

if TYPE_CHECKING:
    from service.core.bundle import ModelBundle

MIRROR = np.array([-1.0, 1.0, 1.0])  # x-mirror: a left hand is solved as the mirrored right-hand problem
SAMPLE_SPACING_M = 0.0015  # dense surface samples for distances
PLANE_GRID_VERSION = "plane-grid:v3"  # part of stored plane grids' keys: bump it when their build changes


class GraspObject:
    """Object data the generator needs: network-frame points and BPS, surface samples, the inside test."""

    def __init__(self, mesh: trimesh.Trimesh, basis: np.ndarray, *, rotation: np.ndarray | None = None,
                 translation: np.ndarray | None = None, spacing: float = SAMPLE_SPACING_M,
                 store: DiskCache | None = None, key: str = "") -> None:
        self.store, self.key = store, key  # where its grids are kept across processes, under this key
        v = np.asarray(mesh.vertices, dtype=np.float64)
        f = np.asarray(mesh.faces, dtype=np.int64)
        r = np.eye(3) if rotation is None else np.asarray(rotation, dtype=np.float64)
        t = np.zeros(3) if translation is None else np.asarray(translation, dtype=np.float64)
        local = (v - t) @ r  # world = R·local + t
        c_local = (local.max(0) + local.min(0)) / 2.0
        self.origin = r @ c_local + t  # world position of the network frame's origin
        self.rotation = r
        self.sdf = MeshSDF(v, f)
        self.mesh = self.sdf.mesh  # repaired (orientation) copy in the world frame
        clean = trimesh.Trimesh(local, f, process=False)
        clean.remove_unreferenced_vertices()
        self.bps: dict[str, np.ndarray] = {}
        self.points: dict[str, np.ndarray] = {}
        for side in ("right", "left"):
            mirror = side == "left"
            rot = r if not mirror else rotations.MIRROR_X @ r @ rotations.MIRROR_X
            try:
                prep = bps_mod.prepare_object_points(clean.vertices, clean.faces, rotation=rot, mirror=mirror)
            except (AssertionError, ValueError, FloatingPointError):  # Loop subdivision fails on broken meshes
                prep = bps_mod.prepare_object_points(clean.vertices, clean.faces, rotation=rot, mirror=mirror,
                                                     sampling="surface")
            self.points[side] = prep.points.astype(np.float32)
            self.bps[side] = bps_mod.encode(prep.points, basis).astype(np.float32)
        n = int(np.clip(float(self.mesh.area) / spacing ** 2, 4000, 60000))
        samples, face_idx = trimesh.sample.sample_surface(self.mesh, n, seed=0)
        self.samples = np.asarray(samples, dtype=np.float64)
        self.sample_faces = np.asarray(face_idx, dtype=np.int64)
        # the polish's planes and the metrics must agree on which side is inside: as the inside test sees it
        self.sample_normals, self.sample_bounds = boundary_sides(self.sdf, self.samples,
                                                                 np.asarray(self.mesh.face_normals)[self.sample_faces])
        self._index()

    def _index(self) -> None:
        """The lookup structures of the points and samples (built, or rebuilt after :meth:`from_arrays`)."""
        # pykdtree: the same nearest neighbours as scipy's cKDTree, about twice as fast on these queries
        self._point_trees = {s: KDTree(p, leafsize=16) for s, p in self.points.items()}
        # distances are to the solid's boundary: faces buried where parts overlap are not part of it
        self._on = self.sample_bounds if self.sample_bounds.any() else np.ones(len(self.samples), dtype=bool)
        self._boundary_faces = self.sample_faces[self._on]
        self._sample_tree = KDTree(np.ascontiguousarray(self.samples[self._on]), leafsize=16)
        self._triangles = np.ascontiguousarray(self.mesh.triangles, dtype=np.float64)

    VERSION = 2  # of the build: part of stored objects' keys (with the sample spacing and the BPS basis)

    def to_arrays(self) -> dict[str, np.ndarray]:
        """The prepared object as named arrays (for :class:`~service.core.cache.DiskCache`): its exact-distance
        structure, network-frame points and BPS codes, surface samples; :meth:`from_arrays` inverts it."""
        out = {f"sdf.{k}": v for k, v in self.sdf.to_arrays().items()}
        out.update(origin=self.origin, rotation=self.rotation, samples=self.samples, sample_faces=self.sample_faces,
                   sample_normals=self.sample_normals, sample_bounds=self.sample_bounds)
        for side in ("right", "left"):
            out[f"points.{side}"], out[f"bps.{side}"] = self.points[side], self.bps[side]
        return out

    @classmethod
    def from_arrays(cls, arrays: dict[str, np.ndarray], *, store: DiskCache | None = None,
                    key: str = "") -> GraspObject:
        obj = cls.__new__(cls)
        obj.store, obj.key = store, key
        obj.sdf = MeshSDF.from_arrays({k[4:]: v for k, v in arrays.items() if k.startswith("sdf.")})
        obj.mesh = obj.sdf.mesh
        obj.origin, obj.rotation = np.asarray(arrays["origin"]), np.asarray(arrays["rotation"])
        obj.points = {s: np.asarray(arrays[f"points.{s}"]) for s in ("right", "left")}
        obj.bps = {s: np.asarray(arrays[f"bps.{s}"]) for s in ("right", "left")}
        obj.samples = np.ascontiguousarray(arrays["samples"])
        obj.sample_faces = np.asarray(arrays["sample_faces"])
        obj.sample_normals = np.asarray(arrays["sample_normals"])
        obj.sample_bounds = np.asarray(arrays["sample_bounds"], dtype=bool)
        obj._index()
        return obj

    @property
    def sdf_report(self) -> dict:
        """How signed distances are computed (method, watertight, repairs) for API responses."""
        return self.sdf.report.as_dict()

    # -- frames -------------------------------------------------------------------------------------------------

    def to_net(self, world: np.ndarray, side: str) -> np.ndarray:
        p = np.asarray(world, dtype=np.float64) - self.origin
        return p * MIRROR if side == "left" else p

    def to_world(self, net: np.ndarray, side: str) -> np.ndarray:
        p = np.asarray(net, dtype=np.float64)
        return (p * MIRROR if side == "left" else p) + self.origin

    def samples_net(self, side: str) -> tuple[np.ndarray, np.ndarray, KDTree]:
        """The surface samples that bound the solid (buried faces left out), their outward normals and a kd-tree,
        in the network frame of ``side``."""
        def build() -> tuple[np.ndarray, np.ndarray, KDTree]:
            s = self.to_net(self.samples[self._on], side)
            n = self.sample_normals[self._on] * (MIRROR if side == "left" else 1.0)
            return s, n, KDTree(np.ascontiguousarray(s), leafsize=16)

        return once_per(self, f"samples:{side}", build)

    def plane_distance(self, side: str, resolution: float = 0.0025, band: float = 0.04) -> PlaneGrid:
        """The polish's signed distance of network-frame points (:class:`PlaneGrid`: the tangent plane of the
        boundary sample nearest their voxel's centre, ``band`` around the surface; for an open mesh, turned around
        where the inside test calls the voxel's centre outside), built once per object and side."""
        def build() -> PlaneGrid:
            s, n_s, tree = self.samples_net(side)
            grid = PlaneGrid.from_samples(s, n_s, resolution, band, tree=tree)
            if self.sdf.report.watertight:
                return grid
            # an open mesh's walls extend past its edges as planes: there the inside test decides
            return grid.outside_where(lambda p: ~self.sdf.contains(self.to_world(p, side)))

        name = f"plane-distance:{side}:{resolution}:{band}"
        return once_per(self, name, lambda: on_disk(
            self.store if self.key else None, "plane-grid", f"{PLANE_GRID_VERSION}:{name}:{self.key}", build,
            PlaneGrid.to_arrays, PlaneGrid.from_arrays))

    def point_distance(self, net_points: np.ndarray, side: str) -> np.ndarray:
        """Unsigned distance of network-frame points [..., 3] to the nearest of the 2048 object points (h2o)."""
        p = np.ascontiguousarray(np.asarray(net_points).reshape(-1, 3), dtype=np.float32)
        d, _ = query_chunks(self._point_trees[side], p, k=1)
        return d.reshape(np.shape(net_points)[:-1])

    # -- signed distance ----------------------------------------------------------------------------------------

    def unsigned_distance(self, world: np.ndarray, k: int = 4, near: float = 0.005,
                          max_distance: float | None = None) -> np.ndarray:
        """Distance of world points [N, 3] to the solid's boundary (the faces that bound it: see
        :func:`~service.core.geometry.sdf.boundary_sides`). Points within ``near`` of a surface sample — where the
        contact and penetration thresholds (±1 mm) lie — get the exact distance to the triangles of their ``k``
        nearest samples (the true distance in practice); farther points the distance to the nearest sample (never
        less than the true distance, and within the sample spacing of it: deep points' depths err on the deep
        side). ``max_distance`` caps the result, and the search for far points stops there (much cheaper)."""
        p = np.ascontiguousarray(np.asarray(world, dtype=np.float64).reshape(-1, 3))
        dk, ic = query_chunks(self._sample_tree, p, k=k, distance_upper_bound=near)
        dk, ic = dk.reshape(len(p), k), ic.reshape(len(p), k)
        out = np.empty(len(p))
        close = np.isfinite(dk[:, 0])
        if (~close).any():
            if max_distance is not None and max_distance <= near:  # far points are beyond the cap
                out[~close] = max_distance
            else:  # beyond a cap the query answers inf, capped below
                bound = None if max_distance is None else max_distance
                out[~close], _ = query_chunks(self._sample_tree, p[~close], k=1, distance_upper_bound=bound)
        if close.any():
            pc, ic = p[close], ic[close]
            ic = np.where(ic < len(self._boundary_faces), ic, ic[:, :1])
            out[close] = nearest_of_triangles(np.ascontiguousarray(pc),
                                              np.ascontiguousarray(self._boundary_faces[ic]), self._triangles)
        return out if max_distance is None else np.minimum(out, max_distance)

    def signed_distance(self, world: np.ndarray, max_distance: float | None = None,
                        outside_max: float | None = None) -> np.ndarray:
        """Signed distance (negative inside) of world points [N, 3]; ``max_distance`` caps magnitudes,
        ``outside_max`` only those of outside points (inside depths stay as they are; far outside points cost
        little)."""
        p = np.asarray(world, dtype=np.float64).reshape(-1, 3)
        inside = self.sdf.contains(p)
        if outside_max is None:
            d = self.unsigned_distance(p, max_distance=max_distance)
        else:
            d = np.empty(len(p))
            cap = outside_max if max_distance is None else min(outside_max, max_distance)
            for sel, m in ((inside, max_distance), (~inside, cap)):
                if sel.any():
                    d[sel] = self.unsigned_distance(p[sel], max_distance=m)
        return np.where(inside, -d, d)


def object_key(mesh: trimesh.Trimesh, rotation: np.ndarray | None, translation: np.ndarray | None) -> str:
    """Cache key of a prepared object: mesh content and pose."""
    pose = ["-" if a is None else np.asarray(a, dtype=np.float64).round(9).tobytes().hex()
            for a in (rotation, translation)]
    return mesh_key("grasp-object", mesh, extra=":".join(pose))


def prepare_object(bundle: ModelBundle, object_mesh: trimesh.Trimesh,
                   object_pose: tuple[np.ndarray, np.ndarray] | None = None) -> tuple[GraspObject, bool]:
    """The cached :class:`GraspObject` of a world-frame mesh (and its pose, if the mesh came posed); → (obj, hit)."""
    r, t = (None, None) if object_pose is None else object_pose
    key = object_key(object_mesh, r, t)
    store, full_key = bundle.disk_cache, f"{key}:{basis_key(bundle)}"
    return bundle.derived.get_or_build(key, lambda: on_disk(
        store, "grasp-object", f"grasp-object:v{GraspObject.VERSION}:{MeshSDF.VERSION}:{SAMPLE_SPACING_M}:{full_key}",
        lambda: GraspObject(object_mesh, bundle_basis(bundle), rotation=r, translation=t, store=store, key=full_key),
        GraspObject.to_arrays, lambda a: GraspObject.from_arrays(a, store=store, key=full_key)))


def basis_key(bundle: ModelBundle) -> str:
    """A short digest of the bundle's BPS basis (the network-frame data derived from it depend on it)."""
    return bundle.derived.get("bps-basis-key", lambda: hashlib.blake2b(
        np.ascontiguousarray(bundle_basis(bundle)).tobytes(), digest_size=8).hexdigest())


def bundle_basis(bundle: ModelBundle) -> np.ndarray:
    """The BPS basis the networks were trained with: ours, or the official ``bps.npz`` beside official networks."""

    def build() -> np.ndarray:
        if bundle.model_dir is not None:
            from pathlib import Path

            p = Path(bundle.model_dir) / "bps.npz"
            if p.is_file() and (Path(bundle.model_dir) / "cgrasp.pt").is_file():
                return bps_mod.load_basis(p)
        return bps_mod.load_basis()

    return bundle.derived.get("bps-basis", build)
