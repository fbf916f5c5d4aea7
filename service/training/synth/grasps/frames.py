"""MANO parameters under a rigid motion of the scene, and their left-hand mirror."""

from __future__ import annotations

import numpy as np

from service.core.bodies.joints import mirror_axis_angle
from service.core.rotations import axis_angle_to_matrix, matrix_to_axis_angle


def transform_mano(global_orient: np.ndarray, transl: np.ndarray, rot: np.ndarray, t: np.ndarray,
                   j0: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """MANO (global_orient, transl) of a hand after the rigid motion x → rot·x + t of the whole scene.

    MANO: v = R0 (v_rest − J0) + J0 + transl. Moved: rot·v + t = (rot R0)(v_rest − J0) + J0 + transl', with
    transl' = rot (J0 + transl) + t − J0. ``j0``: the root joint of the shaped rest hand."""
    r0 = axis_angle_to_matrix(np.asarray(global_orient, dtype=np.float64))
    go = matrix_to_axis_angle(np.asarray(rot) @ r0)
    tr = np.asarray(rot) @ (j0 + np.asarray(transl)) + np.asarray(t) - j0
    return go, tr


def in_object_frame(grasps: dict[str, np.ndarray], rows: np.ndarray, j0: np.ndarray
                    ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(global_orient, transl, palm_direction) [n, 3] of the recorded grasps ``rows`` in their object's own frame: the
    synthesiser's world = R·local + t undone (R, t: each grasp's ``object_rotation``, ``object_translation``)."""
    rt = np.asarray(grasps["object_rotation"][rows], dtype=np.float64).transpose(0, 2, 1)
    t = np.asarray(grasps["object_translation"][rows], dtype=np.float64)
    out = [(*transform_mano(grasps["global_orient"][i], grasps["transl"][i], r, -r @ tt, j0),
            r @ np.asarray(grasps["palm_direction"][i], dtype=np.float64))
           for i, r, tt in zip(rows, rt, t, strict=True)]
    return tuple(np.array([o[k] for o in out]) for k in range(3))


def mirror_grasp(global_orient: np.ndarray, hand_pose: np.ndarray, transl: np.ndarray) -> dict[str, np.ndarray]:
    """Left-hand MANO parameters of the x-mirrored right grasp (DESIGN §3): rotations (x, y, z) → (x, −y, −z),
    translation x → −x. Posing MANO_LEFT with them gives M·(right vertices) when MANO_LEFT is the mirror of
    MANO_RIGHT (its root joint J0ˡ = M·J0ʳ); works on [..., n] arrays."""
    go = mirror_axis_angle(global_orient)
    hp = mirror_axis_angle(hand_pose)
    tr = np.asarray(transl, dtype=np.float64) * np.array([-1.0, 1.0, 1.0])
    return {"global_orient": go, "hand_pose": hp, "transl": tr}
