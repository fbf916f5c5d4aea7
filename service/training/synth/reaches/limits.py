"""Joint limits of the body joints (axis-angle components, radians), written for the right side and the midline;
the left side is their mirror.

Axes at rest (T-pose, y-up, facing +z): knee flexion is +x, hip flexion -x, spine/neck forward bend +x, ankle
plantar flexion +x; for the right arm (along -x) shoulder "down" is +z, "forward" +y, elbow flexion +y, wrist
palm-ward flexion +z. Checked on renders.
"""

from __future__ import annotations

import numpy as np

from service.training.synth.reaches.config import NUM_BODY

_LIMITS_RIGHT = {
    2: ((-2.4, 0.55), (-0.7, 0.7), (-0.7, 0.3)),     # right hip: flex(-x)/ext, rotation, abduction (-z)
    3: ((-0.3, 0.8), (-0.25, 0.25), (-0.15, 0.15)),  # spine1
    5: ((0.0, 2.6), (-0.25, 0.25), (-0.15, 0.15)),    # right knee
    6: ((-0.3, 0.6), (-0.25, 0.25), (-0.15, 0.15)),  # spine2
    8: ((-0.6, 1.0), (-0.4, 0.4), (-0.35, 0.35)),    # right ankle
    9: ((-0.3, 0.5), (-0.25, 0.25), (-0.15, 0.15)),  # spine3
    11: ((-0.9, 0.3), (-0.15, 0.15), (-0.15, 0.15)),  # right foot (toes)
    12: ((-0.6, 0.8), (-0.8, 0.8), (-0.5, 0.5)),     # neck
    14: ((-0.3, 0.3), (-0.4, 0.4), (-0.6, 0.25)),    # right collar (elevation -z)
    15: ((-0.6, 0.7), (-0.8, 0.8), (-0.5, 0.5)),     # head
    17: ((-1.6, 1.6), (-1.0, 1.8), (-1.8, 1.6)),     # right shoulder
    19: ((-0.8, 0.8), (-0.05, 2.6), (-0.25, 0.25)),  # right elbow
    21: ((-1.0, 1.0), (-0.6, 0.6), (-1.2, 1.3)),     # right wrist
}
_MIRROR_SLOT = {2: 1, 5: 4, 8: 7, 11: 10, 14: 13, 17: 16, 19: 18, 21: 20}


def joint_limits() -> tuple[np.ndarray, np.ndarray]:
    """(lower, upper) [22, 3] axis-angle component limits; row 0 (global orient) is unbounded."""
    lo = np.full((NUM_BODY, 3), -np.inf)
    hi = np.full((NUM_BODY, 3), np.inf)
    for j, lim in _LIMITS_RIGHT.items():
        lim = np.array(lim)
        lo[j], hi[j] = lim[:, 0], lim[:, 1]
        if j in _MIRROR_SLOT:  # mirrored: x kept, y and z negate (so their ranges swap ends)
            m = _MIRROR_SLOT[j]
            lo[m] = [lim[0, 0], -lim[1, 1], -lim[2, 1]]
            hi[m] = [lim[0, 1], -lim[1, 0], -lim[2, 0]]
    return lo, hi


def limit_excess(bp: np.ndarray) -> np.ndarray:
    """How far (radians) body poses [B,63] go past the limits at their worst joint component, [B]; 0 inside."""
    lo, hi = joint_limits()
    bp = bp.reshape(-1, NUM_BODY - 1, 3)
    return np.maximum(np.maximum(lo[1:] - bp, bp - hi[1:]), 0).max((1, 2))
