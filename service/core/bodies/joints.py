"""SMPL-X and MANO joint tables: names, parents, left/right mirroring of parameters (DESIGN §3)."""

from __future__ import annotations

import numpy as np

_FINGERS = ("index", "middle", "pinky", "ring", "thumb")  # SMPL-X / MANO finger order

SMPLX_JOINTS: tuple[str, ...] = (
    "pelvis", "left_hip", "right_hip", "spine1", "left_knee", "right_knee", "spine2", "left_ankle", "right_ankle",
    "spine3", "left_foot", "right_foot", "neck", "left_collar", "right_collar", "head", "left_shoulder",
    "right_shoulder", "left_elbow", "right_elbow", "left_wrist", "right_wrist", "jaw", "left_eye_smplhf",
    "right_eye_smplhf",
    *(f"left_{f}{k}" for f in _FINGERS for k in (1, 2, 3)),
    *(f"right_{f}{k}" for f in _FINGERS for k in (1, 2, 3)),
)
SMPLX_PARENTS: tuple[int, ...] = (
    -1, 0, 0, 0, 1, 2, 3, 4, 5, 6, 7, 8, 9, 9, 9, 12, 13, 14, 16, 17, 18, 19, 15, 15, 15,
    20, 25, 26, 20, 28, 29, 20, 31, 32, 20, 34, 35, 20, 37, 38,
    21, 40, 41, 21, 43, 44, 21, 46, 47, 21, 49, 50, 21, 52, 53,
)
NUM_SMPLX_JOINTS = 55
LEFT_WRIST, RIGHT_WRIST = 20, 21
# each side's arm: collar, shoulder, elbow, wrist
ARM_CHAIN: dict[str, tuple[int, int, int, int]] = {"right": (14, 17, 19, 21), "left": (13, 16, 18, 20)}
WRIST: dict[str, int] = {side: chain[3] for side, chain in ARM_CHAIN.items()}
ELBOW: dict[str, int] = {side: chain[2] for side, chain in ARM_CHAIN.items()}
LEFT_HAND_JOINTS = tuple(range(25, 40))
RIGHT_HAND_JOINTS = tuple(range(40, 55))

MANO_JOINTS: tuple[str, ...] = ("wrist", *(f"{f}{k}" for f in _FINGERS for k in (1, 2, 3)))
MANO_PARENTS: tuple[int, ...] = (-1, 0, 1, 2, 0, 4, 5, 0, 7, 8, 0, 10, 11, 0, 13, 14)

# Vertex joints the smplx library appends after the 55 regressed joints, in its order, with the names used in
# annotations.json ("extra_joint_vertices") and the smplx VERTEX_IDS keys they stand for.
EXTRA_JOINT_KEYS: tuple[tuple[str, str], ...] = (
    ("nose", "nose"), ("right_eye", "reye"), ("left_eye", "leye"), ("right_ear", "rear"), ("left_ear", "lear"),
    ("left_big_toe", "LBigToe"), ("left_small_toe", "LSmallToe"), ("left_heel", "LHeel"),
    ("right_big_toe", "RBigToe"), ("right_small_toe", "RSmallToe"), ("right_heel", "RHeel"),
    *((f"left_{f}_tip", f"l{f}") for f in ("thumb", "index", "middle", "ring", "pinky")),
    *((f"right_{f}_tip", f"r{f}") for f in ("thumb", "index", "middle", "ring", "pinky")),
)


def smplx_mirror_permutation() -> np.ndarray:
    """perm[j] = the joint that takes joint j's slot after mirroring (left and right swap, the midline stays)."""
    perm = np.arange(NUM_SMPLX_JOINTS)
    for j, name in enumerate(SMPLX_JOINTS):
        if name.startswith("left_"):
            perm[j] = SMPLX_JOINTS.index("right_" + name[5:])
        elif name.startswith("right_"):
            perm[j] = SMPLX_JOINTS.index("left_" + name[6:])
    return perm


def mirror_axis_angle(aa: np.ndarray) -> np.ndarray:
    """Mirror rotations through the x = 0 plane: M·R·M with M = diag(-1, 1, 1), i.e. (x, y, z) -> (x, -y, -z)."""
    out = np.array(aa, dtype=np.float64, copy=True)
    out[..., 1::3] *= -1.0
    out[..., 2::3] *= -1.0
    return out


def mirror_full_pose(full_pose: np.ndarray) -> np.ndarray:
    """Mirror a SMPL-X full pose [..., 55*3] (axis-angle): conjugate every rotation and swap the left/right slots."""
    fp = np.asarray(full_pose, dtype=np.float64).reshape(*np.shape(full_pose)[:-1], NUM_SMPLX_JOINTS, 3)
    fp = fp[..., smplx_mirror_permutation(), :]
    return mirror_axis_angle(fp).reshape(*fp.shape[:-2], NUM_SMPLX_JOINTS * 3)
