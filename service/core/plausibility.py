"""Could a person stand there? The plausibility of a posed body (DESIGN §7): its centre of mass over its base of
support, its legs on the floor, how far its trunk leans, and whether its head is inside furniture.

World frame, z-up, floor at z = 0, metres. Inputs are numpy arrays of one posed body (vertices [V, 3], joints
[J, 3]); the body's regions (head and leg vertices) come from :func:`body_regions`.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import TYPE_CHECKING

import numpy as np
from scipy.spatial import ConvexHull, QhullError

from service.core.cache import once_per

if TYPE_CHECKING:
    from service.core.bodies.models import SmplxBody

SUPPORT_M = 0.02  # vertices this close to the floor (above or below it) make the base of support
LEG_SUPPORT_M = 0.03  # a leg whose lowest vertex is this close to the floor (above or below it) is supported
ON_HULL_M = 1e-12  # a point this close outside a convex hull's facet is on it (and counts as inside)
COP_DECAY_PER_M = 100.0  # IPMAN's pressure exp(−k·h) of a vertex h above the floor ...
COP_CONTACT_M = 0.1  # ... for vertices up to this high
PELVIS, NECK = 0, 12
HEAD_JOINTS = (15, 22, 23, 24)  # head, jaw, eyes
LEG_JOINTS = {"left": (1, 4, 7, 10), "right": (2, 5, 8, 11)}  # hip, knee, ankle, foot


@dataclass(frozen=True)
class BodyRegions:
    """Vertex ids of a body's head and legs, by the joint each vertex is skinned to most."""

    head: np.ndarray
    legs: dict[str, np.ndarray]


def body_regions(lbs_weights: np.ndarray) -> BodyRegions:
    """The head and leg vertices of a SMPL-X topology from its skinning weights [V, 55]."""
    link = np.asarray(lbs_weights).argmax(1)
    return BodyRegions(head=np.flatnonzero(np.isin(link, HEAD_JOINTS)),
                       legs={side: np.flatnonzero(np.isin(link, joints)) for side, joints in LEG_JOINTS.items()})


def regions_of(body: SmplxBody) -> BodyRegions:
    """:func:`body_regions` of a loaded body model (found once per model)."""
    return once_per(body, "body-regions", lambda: body_regions(body.model.lbs_weights.detach().cpu().numpy()))


def volume_centroid(vertices: np.ndarray, faces: np.ndarray) -> np.ndarray:
    """Centre of mass of closed meshes of uniform density, from signed tetrahedra to the origin: [V, 3] → [3] or
    [B, V, 3] → [B, 3]."""
    v = np.asarray(vertices, dtype=np.float64)
    f = np.asarray(faces, dtype=np.int64)
    a, b, c = v[..., f[:, 0], :], v[..., f[:, 1], :], v[..., f[:, 2], :]
    vol = (a * np.cross(b, c)).sum(-1)  # six times the signed volumes
    return np.einsum("...f,...fc->...c", vol, a + b + c) / (4.0 * vol.sum(-1)[..., None])


def hull_margin(points: np.ndarray, q: np.ndarray) -> float:
    """Signed distance of the 2-D point q to the boundary of the convex hull of 2-D points [N, 2], positive inside;
    a hull without area (fewer than three points, or collinear ones) has no inside; no points: −inf."""
    pts = np.asarray(points, dtype=np.float64).reshape(-1, 2)
    q = np.asarray(q, dtype=np.float64).reshape(2)
    if len(pts) == 0:
        return -np.inf
    try:
        hull = ConvexHull(pts) if len(pts) >= 3 else None
    except QhullError:
        hull = None
    if hull is None:  # no area: the distance to the points' segment (or point), outside
        if len(pts) == 1:
            return -float(np.linalg.norm(q - pts[0]))
        i, j = np.unravel_index(np.argmax(((pts[:, None] - pts[None]) ** 2).sum(-1)), (len(pts), len(pts)))
        return -_segment_distance(q, pts[i], pts[j])
    s = hull.equations[:, :2] @ q + hull.equations[:, 2]  # unit outward normals: signed distances to the edges
    if np.all(s <= 0):
        return float(-s.max())
    return -min(_segment_distance(q, pts[a], pts[b]) for a, b in hull.simplices)


def _segment_distance(q: np.ndarray, a: np.ndarray, b: np.ndarray) -> float:
    e = b - a
    t = np.clip((q - a) @ e / max(float(e @ e), 1e-30), 0.0, 1.0)
    return float(np.linalg.norm(q - (a + t * e)))


def centre_of_pressure(vertices: np.ndarray) -> np.ndarray | None:
    """IPMAN's centre of pressure on the floor [2]: the vertices up to ``COP_CONTACT_M`` above it, each weighted by
    exp(−k·height) (below the floor: weight 1); None when no vertex is that low."""
    v = np.asarray(vertices, dtype=np.float64)
    low = v[:, 2] <= COP_CONTACT_M
    if not low.any():
        return None
    w = np.exp(-COP_DECAY_PER_M * np.clip(v[low, 2], 0.0, None))
    return (w[:, None] * v[low, :2]).sum(0) / w.sum()


def trunk_lean_deg(joints: np.ndarray) -> float:
    """Angle (degrees) between the pelvis→neck vector and the vertical."""
    d = np.asarray(joints, dtype=np.float64)[NECK] - np.asarray(joints, dtype=np.float64)[PELVIS]
    return float(np.degrees(np.arccos(np.clip(d[2] / max(np.linalg.norm(d), 1e-12), -1.0, 1.0))))


def inside_share(points: np.ndarray, hull_of: np.ndarray) -> float:
    """The share of 3-D points inside the convex hull of the points ``hull_of`` (0 for a hull without volume):
    behind every facet plane, points on the boundary counted in (within :data:`ON_HULL_M`)."""
    try:
        planes = ConvexHull(np.asarray(hull_of, dtype=np.float64)).equations  # outward unit normals, offsets
    except QhullError:
        return 0.0
    p = np.asarray(points, dtype=np.float64)
    return float(((p @ planes[:, :3].T + planes[:, 3]) <= ON_HULL_M).all(axis=1).mean())


def plausibility(vertices: np.ndarray, faces: np.ndarray, joints: np.ndarray, regions: BodyRegions,
                 receptacle_hull: np.ndarray | None = None) -> dict:
    """DESIGN §7's plausibility figures of one posed body (JSON-ready): centre of mass and balance margin (cm, the
    floor projection's signed distance to the base of support's boundary, positive inside; None without support),
    whether it is balanced, IPMAN's centre-of-pressure distance (cm), each leg supported, trunk lean (degrees) and
    the share of head vertices inside the receptacle's convex hull (``receptacle_hull``: its vertices)."""
    v = np.asarray(vertices, dtype=np.float64)
    com = volume_centroid(v, faces)
    margin = hull_margin(v[np.abs(v[:, 2]) <= SUPPORT_M, :2], com[:2])
    cop = centre_of_pressure(v)
    legs = {side: bool(abs(v[ids, 2].min()) <= LEG_SUPPORT_M) for side, ids in regions.legs.items()}
    out = {
        "centre_of_mass_m": com.tolist(),
        "balance_margin_cm": None if not np.isfinite(margin) else 100.0 * margin,
        "balanced": bool(np.isfinite(margin) and margin >= 0.0),
        "centre_of_pressure_distance_cm": None if cop is None else 100.0 * float(np.linalg.norm(com[:2] - cop)),
        "left_leg_supported": legs["left"],
        "right_leg_supported": legs["right"],
        "trunk_lean_deg": trunk_lean_deg(joints),
    }
    if receptacle_hull is not None:
        out["head_in_receptacle_share"] = inside_share(v[regions.head], receptacle_hull)
    return out
