"""Volumetric collision queries with python-fcl: body-sized cylinders and arm capsules against a static mesh.

Used by ReachingField's ``"volumetric"`` checks, which replace thin rays by shapes the size of a person.
"""

from __future__ import annotations

import fcl
import numpy as np
import trimesh


def rotations_z_to(directions: np.ndarray) -> np.ndarray:
    """(N, 3, 3) rotations taking +z onto each unit direction (fcl capsules and cylinders lie along local z)."""
    d = directions / np.linalg.norm(directions, axis=1, keepdims=True)
    c = d[:, 2]
    # Rodrigues about k = z × d = (-dy, dx, 0): R = I + [k]x + [k]x² / (1 + c), singular only at d = −z
    kx = np.zeros((len(d), 3, 3))
    kx[:, 0, 2], kx[:, 1, 2] = d[:, 0], d[:, 1]
    kx[:, 2, 0], kx[:, 2, 1] = -d[:, 0], -d[:, 1]
    out = np.eye(3) + kx + (kx @ kx) / np.maximum(1.0 + c, 1e-12)[:, None, None]
    out[c < -1.0 + 1e-12] = np.diag([1.0, -1.0, -1.0])
    return out


class Collider:
    """Boolean collision tests of simple shapes against one triangle mesh (fcl BVH built once)."""

    def __init__(self, mesh: trimesh.Trimesh | None) -> None:
        self._object = None
        self.face_count = 0 if mesh is None else len(mesh.faces)
        if mesh is not None and len(mesh.faces):
            bvh = fcl.BVHModel()
            bvh.beginModel(len(mesh.vertices), len(mesh.faces))
            bvh.addSubModel(np.asarray(mesh.vertices, dtype=np.float64), np.asarray(mesh.faces, dtype=np.int32))
            bvh.endModel()
            self._object = fcl.CollisionObject(bvh, fcl.Transform())
            self._lo, self._hi = np.asarray(mesh.bounds[0]), np.asarray(mesh.bounds[1])
        self._request = fcl.CollisionRequest()

    def _collides(self, shape: fcl.CollisionObject) -> bool:
        return bool(fcl.collide(shape, self._object, self._request, fcl.CollisionResult()))

    def vertical_cylinders(self, centres_xy: np.ndarray, radius: float, z_min: float, z_max: float) -> np.ndarray:
        """True where an upright cylinder (axis at ``centres_xy``, z from ``z_min`` to ``z_max``) hits the mesh."""
        centres_xy = np.asarray(centres_xy, dtype=np.float64).reshape(-1, 2)
        hits = np.zeros(len(centres_xy), dtype=bool)
        if self._object is None or not len(centres_xy):
            return hits
        # Cheap bounding-box cull first: most standing places are far from the furniture.
        near = ((centres_xy + radius >= self._lo[:2]) & (centres_xy - radius <= self._hi[:2])).all(axis=1)
        near &= (z_max >= self._lo[2]) & (z_min <= self._hi[2])
        shape = fcl.CollisionObject(fcl.Cylinder(radius, z_max - z_min), fcl.Transform())
        zc = 0.5 * (z_min + z_max)
        for i in np.flatnonzero(near):
            shape.setTranslation(np.array([centres_xy[i, 0], centres_xy[i, 1], zc]))
            hits[i] = self._collides(shape)
        return hits

    def capsules(self, starts: np.ndarray, ends: np.ndarray, radius: float) -> np.ndarray:
        """True where the capsule swept by a ball of ``radius`` from ``starts[i]`` to ``ends[i]`` hits the mesh."""
        starts = np.asarray(starts, dtype=np.float64).reshape(-1, 3)
        ends = np.asarray(ends, dtype=np.float64).reshape(-1, 3)
        hits = np.zeros(len(starts), dtype=bool)
        if self._object is None or not len(starts):
            return hits
        lo = np.minimum(starts, ends) - radius
        hi = np.maximum(starts, ends) + radius
        near = np.flatnonzero(((hi >= self._lo) & (lo <= self._hi)).all(axis=1))
        axes = ends[near] - starts[near]
        lengths = np.linalg.norm(axes, axis=1)
        rotations = rotations_z_to(axes)
        centres = 0.5 * (starts[near] + ends[near])
        shapes: dict[float, fcl.CollisionObject] = {}
        for k, i in enumerate(near):
            length = round(float(lengths[k]), 9)
            shape = shapes.get(length)
            if shape is None:
                shape = shapes[length] = fcl.CollisionObject(fcl.Capsule(radius, length), fcl.Transform())
            shape.setTransform(fcl.Transform(rotations[k], centres[k]))
            hits[i] = self._collides(shape)
        return hits
