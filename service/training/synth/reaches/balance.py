"""Balance of a posed body: the centre of mass of its closed mesh (uniform density) and how far its floor projection
lies inside the support polygon of the floor contacts."""

from __future__ import annotations

import numpy as np
import torch


def volume_centroid(verts: np.ndarray, faces: np.ndarray) -> np.ndarray:
    """Centre of mass [B,3] of closed meshes of uniform density (signed tetrahedra from the origin)."""
    v = torch.as_tensor(np.asarray(verts), dtype=torch.float64)
    f = torch.as_tensor(faces)
    a, b, c = v[:, f[:, 0]], v[:, f[:, 1]], v[:, f[:, 2]]
    vol = (a * torch.linalg.cross(b, c, dim=-1)).sum(-1)  # six times the signed volumes
    cen = torch.einsum("bf,bfc->bc", vol, a + b + c) / (4.0 * vol.sum(1, keepdim=True))
    return cen.numpy()


def support_margin(verts: np.ndarray, com: np.ndarray, contact_m: float = 0.015) -> np.ndarray:
    """How far (m) the centre of mass's floor projection lies inside the convex hull of the floor contacts (the
    vertices within ``contact_m`` of the lowest one, in the x-z plane); negative outside. [B]."""
    out = np.empty(len(verts))
    for i in range(len(verts)):
        y = verts[i, :, 1]
        pts = verts[i, y < y.min() + contact_m][:, [0, 2]]
        out[i] = _hull_margin(pts, com[i, [0, 2]])
    return out


def _hull_margin(pts: np.ndarray, q: np.ndarray) -> float:
    """Signed distance of q inside the convex hull of 2D points (negative outside)."""
    from scipy.spatial import ConvexHull, QhullError

    if len(pts) < 3:
        return -float(np.min(np.linalg.norm(pts - q, axis=1))) if len(pts) else -np.inf
    try:
        hull = ConvexHull(pts)
    except QhullError:  # degenerate (collinear) contacts: no area to stand on
        return -float(np.min(np.linalg.norm(pts - q, axis=1)))
    s = hull.equations[:, :2] @ q + hull.equations[:, 2]  # unit outward normals: signed distances to the edges
    if np.all(s <= 0):
        return float(-s.max())
    e0 = pts[hull.simplices[:, 0]]
    e = pts[hull.simplices[:, 1]] - e0
    t = np.clip(((q - e0) * e).sum(1) / (e * e).sum(1), 0, 1)
    return -float(np.min(np.linalg.norm(q - (e0 + t[:, None] * e), axis=1)))
