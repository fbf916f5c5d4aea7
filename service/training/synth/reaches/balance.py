"""Balance of a synthesised body in the canonical frame (y-up): the centre of mass of its closed mesh and how far its
floor projection lies inside the support polygon of the floor contacts (DESIGN §7's figures,
:mod:`service.core.plausibility`, with the synthesiser's contact band)."""

from __future__ import annotations

import numpy as np

from service.core.plausibility import hull_margin, volume_centroid

__all__ = ["support_margin", "volume_centroid"]


def support_margin(verts: np.ndarray, com: np.ndarray, contact_m: float = 0.015) -> np.ndarray:
    """How far (m) the centre of mass's floor projection lies inside the convex hull of the floor contacts (the
    vertices within ``contact_m`` of the lowest one, in the x-z plane); negative outside. [B]."""
    out = np.empty(len(verts))
    for i in range(len(verts)):
        y = verts[i, :, 1]
        out[i] = hull_margin(verts[i, y < y.min() + contact_m][:, [0, 2]], com[i, [0, 2]])
    return out
