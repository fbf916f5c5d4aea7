"""Balance of a synthesised body in the canonical frame (y-up): the centre of mass of its closed mesh and how far its
floor projection lies inside the support polygon of the floor contacts (DESIGN §7's figures,
:mod:`service.core.plausibility`, with the synthesiser's contact band)."""

from __future__ import annotations

import numpy as np

from service.core.plausibility import hull_margin, volume_centroid

__all__ = ["support_margin", "trunk_lean_deg", "volume_centroid"]

PELVIS, NECK = 0, 12


def support_margin(verts: np.ndarray, com: np.ndarray, contact_m: float = 0.015) -> np.ndarray:
    """How far (m) the centre of mass's floor projection lies inside the convex hull of the floor contacts (the
    vertices within ``contact_m`` of the lowest one, in the x-z plane); negative outside. [B]."""
    out = np.empty(len(verts))
    for i in range(len(verts)):
        y = verts[i, :, 1]
        out[i] = hull_margin(verts[i, y < y.min() + contact_m][:, [0, 2]], com[i, [0, 2]])
    return out


def trunk_lean_deg(joints: np.ndarray) -> np.ndarray:
    """Trunk lean (degrees) [B] of canonical bodies' joints [B, J, 3] (y up): the pelvis→neck vector's angle to the
    vertical, DESIGN §7's figure."""
    d = np.asarray(joints, dtype=np.float64)[:, NECK] - np.asarray(joints, dtype=np.float64)[:, PELVIS]
    return np.degrees(np.arccos(np.clip(d[:, 1] / np.linalg.norm(d, axis=1), -1.0, 1.0)))
