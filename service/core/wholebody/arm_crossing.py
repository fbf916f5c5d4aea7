"""Arms through the furniture, found on the posed skeleton.

Penetration is measured at vertices, so a forearm that crosses a thin panel between two of them can score none.
Points every few millimetres along the arm's bones (shoulder → elbow → wrist → middle knuckle), tested against the
receptacle's exact inside test, show such a crossing whatever the vertex spacing. The receptacle's distance grid,
when given, decides every point it puts well away from the surface, so that only a thin band is tested exactly.
"""

from __future__ import annotations

from collections.abc import Callable

import numpy as np

PointTest = Callable[[np.ndarray], np.ndarray]  # points [P, 3] -> [P] (bool inside, or float signed distance)

# shoulder, elbow, wrist and middle-finger knuckle (SMPL-X joint indices)
ARM_BONES: dict[str, tuple[int, int, int, int]] = {"left": (16, 18, 20, 28), "right": (17, 19, 21, 43)}
BONE_STEP_M = 0.004  # spacing of the points tested on each bone: thinner panels than this can be missed
GRID_SURE_M = 0.015  # points the grid puts farther than this from the surface take its sign (its cells are 1 cm)


def bone_points(joints: np.ndarray, side: str, step: float = BONE_STEP_M) -> np.ndarray:
    """[N, P, 3] points at most ``step`` apart along the ``side`` arm's bones of each skeleton (joints [N, J, 3])."""
    pts = np.asarray(joints, dtype=np.float64)[:, list(ARM_BONES[side])]
    starts, ends = pts[:, :-1], pts[:, 1:]
    k = max(2, int(np.ceil(np.linalg.norm(ends - starts, axis=-1).max() / step)) + 1)
    t = np.linspace(0.0, 1.0, k)[None, None, :, None]
    return (starts[:, :, None] + t * (ends - starts)[:, :, None]).reshape(len(pts), -1, 3)


def arms_through(joints: np.ndarray, side: str, inside: PointTest, field: PointTest | None = None) -> np.ndarray:
    """[N] bool: the ``side`` arm's bones of each posed skeleton (joints [N, J, 3], SMPL-X order) pass inside the
    receptacle (``inside``: exact, points [P, 3] -> bool [P]); ``field`` (approximate signed distances to the same
    receptacle) decides the points it puts more than ``GRID_SURE_M`` from the surface."""
    pts = bone_points(joints, side)
    flat = pts.reshape(-1, 3)
    if field is None:
        hit = np.asarray(inside(flat), dtype=bool)
    else:
        g = np.asarray(field(flat))
        hit = g < -GRID_SURE_M
        band = np.abs(g) <= GRID_SURE_M
        if band.any():
            hit[band] = np.asarray(inside(flat[band]), dtype=bool)
    return hit.reshape(pts.shape[:2]).any(axis=1)
