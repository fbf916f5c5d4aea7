"""Named hand poses (flat, fist, per-finger curls) computed from a hand model's own rest joints.

MANO / SMPL-X finger rotations are axis-angle in the canonical (rest) frame, so a flexion axis depends on where the
finger points at rest. Here each finger's flexion axis is (phalanx direction) x (palm normal), which bends the
finger towards the palm, and adduction turns the long fingers towards the middle finger about the palm normal.
Poses are for the right hand; ``mirror`` gives the left one (DESIGN §3: (x, y, z) -> (x, -y, -z)).
"""

from __future__ import annotations

import numpy as np

from service.core.bodies.joints import mirror_axis_angle
from service.core.vectors import unit

# MANO joint ids (wrist = 0): index 1-3, middle 4-6, pinky 7-9, ring 10-12, thumb 13-15
FINGER_JOINTS = {"index": (1, 2, 3), "middle": (4, 5, 6), "pinky": (7, 8, 9), "ring": (10, 11, 12),
                 "thumb": (13, 14, 15)}


def _rot(axis: np.ndarray, angle: float) -> np.ndarray:
    a = unit(axis)
    k = np.array([[0, -a[2], a[1]], [a[2], 0, -a[0]], [-a[1], a[0], 0]])
    return np.eye(3) + np.sin(angle) * k + (1 - np.cos(angle)) * k @ k


def _to_aa(r: np.ndarray) -> np.ndarray:
    angle = np.arccos(np.clip((np.trace(r) - 1) / 2, -1.0, 1.0))
    if angle < 1e-8:
        return np.zeros(3)
    axis = np.array([r[2, 1] - r[1, 2], r[0, 2] - r[2, 0], r[1, 0] - r[0, 1]]) / (2 * np.sin(angle))
    return axis * angle


def palm_normal(joints: np.ndarray) -> np.ndarray:
    """Unit normal out of the palm of a right hand at rest, from its joints [16,3] (wrist, index1, pinky1)."""
    a = joints[FINGER_JOINTS["index"][0]] - joints[0]
    b = joints[FINGER_JOINTS["pinky"][0]] - joints[0]
    return unit(np.cross(a, b))  # right hand: index x pinky points out of the palm


def curl_pose(joints: np.ndarray, flex: dict[str, tuple[float, float, float]], adduct: float = 0.0,
              thumb_oppose: float = 0.0) -> np.ndarray:
    """A right-hand pose [45] bending each finger's three joints by ``flex[finger]`` radians towards the palm.

    ``adduct`` in [0, 1] closes the spread of the long fingers towards the middle finger; ``thumb_oppose``
    (radians) swings the thumb's first joint under the palm about the hand's long axis."""
    n = palm_normal(joints)
    pose = np.zeros((16, 3))
    middle_dir = unit(joints[FINGER_JOINTS["middle"][1]] - joints[FINGER_JOINTS["middle"][0]])
    hand_axis = unit(joints[FINGER_JOINTS["middle"][0]] - joints[0])
    for finger, ids in FINGER_JOINTS.items():
        angles = flex.get(finger, (0.0, 0.0, 0.0))
        for k, j in enumerate(ids):
            child = joints[j + 1] if k < 2 else joints[j] + (joints[j] - joints[j - 1])
            d = unit(child - joints[j])
            r = np.eye(3)
            if k == 0 and finger != "thumb" and adduct:
                dp = unit(d - (d @ n) * n)
                mp = unit(middle_dir - (middle_dir @ n) * n)
                ang = np.arctan2(np.cross(dp, mp) @ n, dp @ mp)
                r = _rot(n, adduct * ang)
                d = r @ d
            if k == 0 and finger == "thumb" and thumb_oppose:
                r = _rot(hand_axis, thumb_oppose)
                if (r @ d) @ n < d @ n:  # swing towards the palm side
                    r = _rot(hand_axis, -thumb_oppose)
                d = r @ d
            if finger == "thumb":
                # the thumb folds across the palm: about the hand's long axis, towards the palm side
                sweep = _rot(hand_axis, angles[k])
                r = (sweep if (sweep @ d) @ n >= d @ n else _rot(hand_axis, -angles[k])) @ r
            else:
                r = _rot(np.cross(d, n), angles[k]) @ r
            pose[j] = _to_aa(r)
    return pose[1:].reshape(45)


def fist_pose(joints: np.ndarray) -> np.ndarray:
    """A closed fist for the right hand whose rest joints [16,3] are given."""
    long = (1.35, 1.5, 1.0)
    return curl_pose(joints, {"index": long, "middle": long, "ring": long, "pinky": long,
                              "thumb": (0.5, 0.5, 0.6)}, adduct=0.8, thumb_oppose=0.0)


def mirror(pose: np.ndarray) -> np.ndarray:
    """The left-hand pose of a right-hand pose (and back)."""
    return mirror_axis_angle(pose)
