"""Obstacle scenes: the receptacle plus extra obstacles as one mesh with its ray, collision and distance structures,
kept in an LRU cache keyed by the content hash of the meshes as sent."""

from __future__ import annotations

import threading
from collections import OrderedDict
from collections.abc import Callable, Sequence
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


class SceneCache:
    """Thread-safe LRU of :class:`ObstacleScene` by content key; size 0 disables caching."""

    def __init__(self, maxsize: int = 32) -> None:
        self.maxsize = maxsize
        self._items: OrderedDict[str, ObstacleScene] = OrderedDict()
        self._lock = threading.Lock()
        self.hits = 0
        self.misses = 0

    def get_or_build(self, key: str, build: Callable[[], ObstacleScene]) -> tuple[ObstacleScene, bool]:
        """Return the cached scene for ``key`` (and True), or build, store and return it (and False)."""
        with self._lock:
            scene = self._items.get(key)
            if scene is not None:
                self._items.move_to_end(key)
                self.hits += 1
                return scene, True
            self.misses += 1
        scene = build()
        if self.maxsize > 0:
            with self._lock:
                self._items[key] = scene
                self._items.move_to_end(key)
                while len(self._items) > self.maxsize:
                    self._items.popitem(last=False)
        return scene, False

    def __len__(self) -> int:
        return len(self._items)
