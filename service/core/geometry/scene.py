"""Obstacle scenes: the receptacle plus extra obstacles as one mesh with its ray, collision and distance structures,
kept in an LRU cache keyed by the content hash of the meshes as sent."""

from __future__ import annotations

import threading
from collections.abc import Sequence
from dataclasses import dataclass, field

import trimesh

from service.core.geometry.collision import Collider
from service.core.geometry.distance_field import ReceptacleDistanceField
from service.core.geometry.mesh import RepairReport
from service.core.geometry.raycast import RayCaster


@dataclass
class ObstacleScene:
    """Everything that blocks an arm or a body: one concatenated mesh, its Embree caster and (lazily) fcl BVH."""

    mesh: trimesh.Trimesh | None
    repairs: list[RepairReport] = field(default_factory=list)
    key: str = ""

    def __post_init__(self) -> None:
        self.caster = RayCaster(self.mesh)
        self._collider: Collider | None = None
        self._field: ReceptacleDistanceField | None = None
        self._lock = threading.Lock()

    @classmethod
    def from_meshes(cls, meshes: Sequence[trimesh.Trimesh], repairs: Sequence[RepairReport] = (),
                    key: str = "") -> ObstacleScene:
        parts = [m for m in meshes if m is not None and len(m.faces)]
        mesh = None
        if len(parts) == 1:
            mesh = parts[0]
        elif parts:
            mesh = trimesh.util.concatenate(parts)
        return cls(mesh=mesh, repairs=list(repairs), key=key)

    @property
    def face_count(self) -> int:
        return 0 if self.mesh is None else len(self.mesh.faces)

    @property
    def distance_field(self) -> ReceptacleDistanceField | None:
        """The signed-distance grid for optimisation losses, built on first use; None when nothing blocks."""
        with self._lock:
            if self._field is None and self.mesh is not None:
                self._field = ReceptacleDistanceField(self.mesh)
            return self._field

    @property
    def collider(self) -> Collider:
        """The fcl collision structure, built on first use (only volumetric checks need it)."""
        with self._lock:
            if self._collider is None:
                self._collider = Collider(self.mesh)
            return self._collider
