"""Left/right symmetry of the stand-in body: the x-mirror vertex map and the symmetrised vertices and joints (so
the left hand is exactly the mirror of the right, DESIGN §3)."""

from __future__ import annotations

import numpy as np
from scipy.spatial import cKDTree

from service.core.bodies.joints import (
    smplx_mirror_permutation,
)

MIRROR = np.array([-1.0, 1.0, 1.0])


def mirror_map(v: np.ndarray, tol: float = 1e-3) -> tuple[np.ndarray, np.ndarray]:
    """For each vertex the vertex at its mirror image (x -> -x), and a mask of vertices whose map is mutual."""
    dist, idx = cKDTree(v).query(v * MIRROR)
    ok = (dist < tol) & (idx[idx] == np.arange(len(v)))
    idx = np.where(ok, idx, np.arange(len(v)))
    return idx, ok


def symmetrise_vertices(v: np.ndarray, mirror: np.ndarray, ok: np.ndarray) -> np.ndarray:
    """Average [..., V, 3] with its mirror image where the mirror map holds."""
    out = v.copy()
    out[..., ok, :] = 0.5 * (v[..., ok, :] + v[..., mirror[ok], :] * MIRROR)
    return out


def symmetrise_joints(j: np.ndarray) -> np.ndarray:
    return 0.5 * (j + j[..., smplx_mirror_permutation(), :] * MIRROR)
