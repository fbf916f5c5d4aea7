"""Ray casting: one facade over Embree (embreex through trimesh) that answers batched any-hit queries.

The acceleration structure is built once per mesh, when the caster is made; callers keep casters in a
:class:`~service.core.cache.LRUCache` so that a receptacle sent again costs no rebuild.
"""

from __future__ import annotations

import numpy as np
import trimesh
from trimesh.ray.ray_pyembree import RayMeshIntersector


class RayCaster:
    """Batched any-hit queries against one static triangle mesh; an empty mesh blocks nothing."""

    engine = "embree"

    def __init__(self, mesh: trimesh.Trimesh | None) -> None:
        self.face_count = 0 if mesh is None else len(mesh.faces)
        self._intersector: RayMeshIntersector | None = None
        if self.face_count:
            self._intersector = RayMeshIntersector(mesh)
            # Build the Embree scene now rather than on the first query, so that build cost is paid (and
            # cached) where the caster is made.
            self._intersector.intersects_any(np.zeros((1, 3)), np.array([[0.0, 0.0, 1.0]]))

    def any_hit(self, origins: np.ndarray, directions: np.ndarray) -> np.ndarray:
        """True where the ray ``origin + t·direction`` (t ≥ 0, unbounded) hits any triangle, from either side.

        ``origins`` may be one point (3,) shared by all rays or one per ray (N, 3); ``directions`` is (N, 3).
        """
        directions = np.asarray(directions, dtype=np.float64).reshape(-1, 3)
        n = len(directions)
        if n == 0 or self._intersector is None:
            return np.zeros(n, dtype=bool)
        origins = np.asarray(origins, dtype=np.float64)
        if origins.ndim == 1:
            origins = np.broadcast_to(origins, directions.shape)
        return np.asarray(self._intersector.intersects_any(origins.reshape(-1, 3), directions), dtype=bool)

    def first_hit(self, origins: np.ndarray, directions: np.ndarray) -> np.ndarray:
        """Distance along each unit ``direction`` from its origin to the nearest triangle (inf where none), with
        origins as for :meth:`any_hit`."""
        directions = np.asarray(directions, dtype=np.float64).reshape(-1, 3)
        out = np.full(len(directions), np.inf)
        if not len(directions) or self._intersector is None:
            return out
        origins = np.broadcast_to(np.asarray(origins, dtype=np.float64), directions.shape).reshape(-1, 3)
        _, rays, points = self._intersector.intersects_id(origins, directions, multiple_hits=False,
                                                          return_locations=True)
        out[rays] = ((points - origins[rays]) * directions[rays]).sum(1)
        return out

    def free(self, origins: np.ndarray, directions: np.ndarray) -> np.ndarray:
        """True where the ray hits nothing (the complement of :meth:`any_hit`)."""
        return ~self.any_hit(origins, directions)
