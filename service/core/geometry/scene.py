"""Obstacle scenes: the receptacle plus extra obstacles as one mesh with its ray, collision and distance structures,
kept in an LRU cache keyed by the content hash of the meshes as sent.

The distance grid is built on first use and only of the parts that reach into a region when one is asked for (the
parts a body around the object can touch; a part is never cut, so closed parts stay closed); with a
:class:`~service.core.cache.DiskCache` it is loaded from there when any process built it before.
"""

from __future__ import annotations

import threading
from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import TYPE_CHECKING

import numpy as np
import trimesh

from service.core.cache import DiskCache, array_bytes, mesh_key, on_disk
from service.core.geometry.collision import Collider
from service.core.geometry.mesh import RepairReport, part_labels
from service.core.geometry.raycast import RayCaster

if TYPE_CHECKING:
    from service.core.geometry.distance_field import ReceptacleDistanceField

Region = tuple[np.ndarray, np.ndarray]  # (lo, hi) corners, world frame
REGION_CELL_M = 0.5  # objects in one cell of this lattice share the structures of a scene larger than a region
EMBREE_BYTES_PER_FACE = 200  # resident bytes of a ray scene, measured (docs/decisions/cold-start.md)
FCL_BYTES_PER_FACE = 550  # and of an fcl collision structure


PARTS_VERSION = 1  # of :func:`part_bounds`; part of stored parts' keys


def part_bounds(mesh: trimesh.Trimesh) -> dict[str, np.ndarray]:
    """The connected part of every face (``labels`` [F]) and each part's bounding box (``lo``, ``hi`` [P, 3])."""
    labels = part_labels(mesh)
    tris = np.asarray(mesh.vertices)[np.asarray(mesh.faces)]
    order = np.argsort(labels, kind="stable")
    starts = np.flatnonzero(np.r_[True, np.diff(labels[order]) != 0])
    return {"labels": labels, "lo": np.minimum.reduceat(tris.min(1)[order], starts),
            "hi": np.maximum.reduceat(tris.max(1)[order], starts)}


@dataclass
class ObstacleScene:
    """Everything that blocks an arm or a body: one concatenated mesh, its Embree caster and (lazily) fcl BVH."""

    mesh: trimesh.Trimesh | None
    repairs: list[RepairReport] = field(default_factory=list)
    key: str = ""
    store: DiskCache | None = field(default=None, repr=False)  # where built grids are kept across processes

    def __post_init__(self) -> None:
        self.caster = RayCaster(self.mesh)
        self._forget_mesh_cache()
        self._colliders: dict[str, Collider] = {}
        self._fields: dict[str, ReceptacleDistanceField] = {}
        self._parts: tuple[np.ndarray, np.ndarray, np.ndarray] | None = None  # face labels, part lo, part hi
        self._lock = threading.Lock()

    @classmethod
    def from_meshes(cls, meshes: Sequence[trimesh.Trimesh], repairs: Sequence[RepairReport] = (),
                    key: str = "", store: DiskCache | None = None) -> ObstacleScene:
        parts = [m for m in meshes if m is not None and len(m.faces)]
        mesh = None
        if len(parts) == 1:
            mesh = parts[0]
        elif parts:
            mesh = trimesh.util.concatenate(parts)
        return cls(mesh=mesh, repairs=list(repairs), key=key, store=store)

    @property
    def face_count(self) -> int:
        return 0 if self.mesh is None else len(self.mesh.faces)

    @property
    def distance_field(self) -> ReceptacleDistanceField | None:
        """The signed-distance grid of the whole scene for optimisation losses, built on first use; None when nothing
        blocks."""
        return self.distance_field_near(None)

    def distance_field_near(self, region: Region | None, *, cell_key: str = "") -> ReceptacleDistanceField | None:
        """The signed-distance grid of the parts whose bounds reach into ``region`` (all parts for None, or when
        all reach into it), built on first use or loaded from the disk cache; None when nothing blocks. ``cell_key``
        names the region in cache keys (regions of one key must select the same parts)."""
        if self.mesh is None:
            return None
        faces = self.faces_near(region)
        if faces is not None and not len(faces):
            return None
        name = "all" if faces is None else f"near:{cell_key}"
        with self._lock:
            if name not in self._fields:
                # (torch and numba come in here, with the first grid: ray casts and collisions need neither)
                from service.core.geometry.distance_field import FIELD_VERSION, ReceptacleDistanceField

                mesh = self.mesh if faces is None else self.mesh.submesh([faces], append=True)
                # the whole mesh's part labels, when faces_near has them (a submesh's parts are its own)
                labels = self._parts[0] if faces is None and self._parts is not None else None
                key = f"receptacle-field:v{FIELD_VERSION}:{mesh_key('mesh', mesh)}"
                self._fields[name] = on_disk(self.store, "receptacle-field", key,
                                             lambda: ReceptacleDistanceField(mesh, labels=labels),
                                             ReceptacleDistanceField.to_arrays, ReceptacleDistanceField.from_arrays)
                self._forget_mesh_cache()
            return self._fields[name]

    def faces_near(self, region: Region | None) -> np.ndarray | None:
        """The faces of the connected parts whose bounding boxes overlap ``region``, or None when that is all."""
        if region is None or self.mesh is None:
            return None
        if self._parts is None:
            parts = on_disk(self.store, "scene-parts", f"scene-parts:v{PARTS_VERSION}:{mesh_key('mesh', self.mesh)}",
                            lambda: part_bounds(self.mesh), lambda a: a, lambda a: a)
            self._parts = parts["labels"], parts["lo"], parts["hi"]
        labels, lo, hi = self._parts
        near = np.all((lo <= region[1]) & (hi >= region[0]), axis=1)
        if near.all():
            return None
        return np.flatnonzero(near[labels])

    def _forget_mesh_cache(self) -> None:
        """Drop what trimesh cached on the mesh while a structure was built (edges, adjacency, a second ray scene:
        several times the mesh's own arrays); later builds recompute what they need from vertices and faces."""
        if self.mesh is not None:
            self.mesh._cache.clear()

    def nbytes(self) -> int:
        """Resident bytes of what the scene holds: its mesh, grids and the structures derived once on it (see
        :func:`~service.core.cache.once_per`), the ray and collision structures estimated per face."""
        if self.mesh is None:
            return 0
        faces = len(self.mesh.faces)
        total = array_bytes(np.asarray(self.mesh.vertices), np.asarray(self.mesh.faces),
                            [v for v in self.mesh._cache.cache.values() if isinstance(v, np.ndarray)])
        total += EMBREE_BYTES_PER_FACE * faces
        total += FCL_BYTES_PER_FACE * sum(c.face_count for c in self._colliders.values())
        total += sum(f.values_zyx.nbytes for f in self._fields.values())
        for value in self.__dict__.get("_derived_once", {}).values():
            total += value.nbytes() if callable(getattr(value, "nbytes", None)) else array_bytes(value)
        return total

    @property
    def collider(self) -> Collider:
        """The fcl collision structure of the whole scene, built on first use (only volumetric checks need it)."""
        return self.collider_near(None)

    def collider_near(self, region: Region | None, *, cell_key: str = "") -> Collider:
        """The fcl collision structure of the parts whose bounds reach into ``region`` (all parts for None, or when
        all reach into it): shapes inside the region collide with nothing else. Built on first use."""
        faces = self.faces_near(region)
        name = "all" if faces is None else f"near:{cell_key}"
        with self._lock:
            if name not in self._colliders:
                mesh = self.mesh if faces is None or not len(faces) else self.mesh.submesh([faces], append=True)
                self._colliders[name] = Collider(mesh if faces is None or len(faces) else None)
                self._forget_mesh_cache()
            return self._colliders[name]
