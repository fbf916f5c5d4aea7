"""The records of a reach dataset: their fields, CReach's condition vector, the canonical frame they are stored in
and the mirroring that makes a left reach of each right one."""

from __future__ import annotations

import numpy as np

from service.core.bodies.joints import WRIST, mirror_full_pose
from service.core.rotations import axis_angle_to_matrix, matrix_to_axis_angle
from service.training.synth.reaches.kit import body_kit
from service.training.synth.reaches.posing import pose_smplx

# The fields of a record, in the order they are stored, with their per-record shapes.
RECORD_FIELDS: dict[str, tuple[int, ...]] = {
    "condition": (15,),        # CReach decoder condition: height 1, dir 3, betas 10, grasp_type 1 (notes §1.3)
    "fullpose": (165,),        # axis-angle, 55 joints in SMPL-X order (global orient first), flat_hand_mean
    "transl": (3,),            # SMPL-X transl in the canonical frame
    "transl_rel": (3,),        # transl minus the reaching wrist joint (CReach's trans target)
    "wrist": (3,),             # the reaching wrist joint (x = z = 0 up to rounding)
    "height": (),              # wrist height = CReach's obj_loc
    "direction": (3,),         # unit (elbow - wrist) of the reaching arm
    "betas": (10,),
    "gender": (),              # 0 female, 1 male
    "grasp_type": (),          # 0 right, 1 left
    "target_height": (),       # the sampled target height
    "target_direction": (3,),  # the sampled arm direction
    "wrist_error": (),         # metres, |wrist - target|
    "direction_error_deg": (),
    "com_margin": (),          # metres the centre of mass lies inside the support polygon
    "gaze_error_deg": (),
    "style": (),               # index into STYLES
    "arm_style": (),           # index into ARM_STYLES
    "target_id": (),           # records of one target (kept starts and mirrors) share it
    "reach_id": (),            # a right reach and its mirror share it
}


def canonicalise(gender: str, fullpose: np.ndarray, transl: np.ndarray, betas: np.ndarray, side: int = 0
                 ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """The canonical frame of the notes (§2.3, §2.5): yaw the body about the vertical axis through the reaching
    wrist so the root's local z axis projects onto +z, put the wrist at x = z = 0 and the lowest vertex at y = 0.

    Returns (fullpose, transl, vertices, joints) of the canonical body (one smplx pass; the rigid motion is applied
    to the posed vertices, which is exact)."""
    fullpose = np.array(fullpose, dtype=np.float64)
    transl = np.array(transl, dtype=np.float64)
    j0 = body_kit(gender).rest_joints(betas)[:, 0]
    wrist_id = WRIST["right"] if side == 0 else WRIST["left"]
    verts, joints = pose_smplx(gender, fullpose, transl, betas)
    R = axis_angle_to_matrix(fullpose[:, :3])
    fz = R[:, :, 2]
    yaw = np.arctan2(fz[:, 0], fz[:, 2])  # rotate by -yaw about y
    c, s = np.cos(-yaw), np.sin(-yaw)
    Ry = np.zeros((len(yaw), 3, 3))
    Ry[:, 0, 0], Ry[:, 0, 2], Ry[:, 1, 1], Ry[:, 2, 0], Ry[:, 2, 2] = c, s, 1.0, -s, c
    w = joints[:, wrist_id][:, None]
    fullpose[:, :3] = matrix_to_axis_angle(Ry @ R)
    transl = np.einsum("bij,bj->bi", Ry, transl + j0 - w[:, 0]) + w[:, 0] - j0
    verts = (verts - w) @ Ry.transpose(0, 2, 1) + w
    joints = (joints - w) @ Ry.transpose(0, 2, 1) + w
    shift = np.zeros_like(transl)
    shift[:, 0] = -joints[:, wrist_id, 0]
    shift[:, 2] = -joints[:, wrist_id, 2]
    shift[:, 1] = -verts[..., 1].min(1)
    return fullpose, transl + shift, verts + shift[:, None], joints + shift[:, None]


def mirror_records(rec: dict[str, np.ndarray]) -> dict[str, np.ndarray]:
    """Left reaches from right ones (notes §2.5): M·R·M per joint, slots swapped, transl.x and x-vectors negated."""
    out = {k: np.array(v, copy=True) for k, v in rec.items()}
    out["fullpose"] = mirror_full_pose(rec["fullpose"]).astype(rec["fullpose"].dtype)
    for k in ("transl", "transl_rel", "wrist", "direction", "target_direction"):
        out[k][:, 0] = -rec[k][:, 0]
    out["grasp_type"] = 1 - rec["grasp_type"]
    out["condition"] = make_condition(out["height"], out["direction"], out["betas"], out["grasp_type"])
    return out


def make_condition(height: np.ndarray, direction: np.ndarray, betas: np.ndarray, grasp_type: np.ndarray
                   ) -> np.ndarray:
    """CReach's 15 decoder conditions in the notes' order (§1.3): height, direction, betas, grasp type."""
    return np.concatenate([np.asarray(height)[:, None], direction, betas, np.asarray(grasp_type)[:, None]],
                          1).astype(np.float32)
