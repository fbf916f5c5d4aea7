"""Force closure of point contacts with Coulomb friction, and its Ferrari–Canny quality."""

from __future__ import annotations

import numpy as np
from scipy.spatial import ConvexHull, QhullError

from service.core.vectors import unit

FRICTION = 0.5
FC_MIN_EPSILON = 1e-3


def force_closure(points: np.ndarray, normals: np.ndarray, friction: float = FRICTION, n_edges: int = 8,
                  min_epsilon: float = FC_MIN_EPSILON) -> tuple[bool, float]:
    """Force-closure test of point contacts with Coulomb friction on a rigid object.

    ``points`` [N,3] on the surface, ``normals`` [N,3] the object's outward normals there. Each friction cone
    (half-angle atan(friction)) is linearised by ``n_edges`` unit forces pushing into the object; the wrenches
    (force, torque about the contacts' centroid divided by their largest distance from it) span 6D. The grasp is
    force-closure iff the origin lies strictly inside their convex hull; the returned quality is the radius of the
    largest origin-centred ball in the hull (Ferrari–Canny ε), ≤ 0 when not closed. Closed means ε ≥ min_epsilon."""
    p = np.asarray(points, dtype=np.float64).reshape(-1, 3)
    n = unit(np.asarray(normals, dtype=np.float64).reshape(-1, 3))
    if len(p) < 2:
        return False, 0.0
    inward = -n
    helper = np.where(np.abs(inward[:, :1]) < 0.9, np.array([[1.0, 0, 0]]), np.array([[0, 1.0, 0]]))
    t1 = unit(np.cross(inward, helper))
    t2 = np.cross(inward, t1)
    ang = 2 * np.pi * np.arange(n_edges) / n_edges
    f = (inward[:, None] + friction * (np.cos(ang)[None, :, None] * t1[:, None] + np.sin(ang)[None, :, None]
                                      * t2[:, None]))
    f /= np.linalg.norm(f, axis=-1, keepdims=True)
    c = p.mean(0)
    rho = max(float(np.linalg.norm(p - c, axis=1).max()), 1e-6)
    tau = np.cross((p - c)[:, None], f) / rho
    w = np.concatenate([f, tau], -1).reshape(-1, 6)
    try:
        hull = ConvexHull(w)
    except (QhullError, ValueError):
        return False, 0.0  # wrenches not full-dimensional: some direction can never be resisted
    offsets = hull.equations[:, -1]  # normal·x + offset ≤ 0 inside; unit normals
    eps = float(-offsets.max())
    return eps >= min_epsilon, eps
